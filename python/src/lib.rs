//! The `stereoflow` Python module: the crate's model, benchmark metrics and map readers
//! over numpy arrays. Every function calls the code the command line runs, so results
//! equal the CLI's; the GIL is released while the model or the metrics work.

use numpy::ndarray::{Array2, Array3, ArrayViewD};
use numpy::{IntoPyArray, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyTuple;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use stereoflow::datasets::{middlebury, DatasetKind, DatasetSpec};
use stereoflow::engine::runner::{
    check_schedule, run_pair, Budget, Engine, EngineSpec, NoiseSource, PairMaps, PairRun,
    StageTimes, WeightsSource,
};
use stereoflow::engine::samples::Reduce;
use stereoflow::eval::{score_frame, EvalJob, Frame, Ranking, RankingKind};
use stereoflow::evaluation::metrics::{Protocol, ProtocolName};
use stereoflow::evaluation::report::json::to_json;
use stereoflow::evaluation::scores::{assemble, ImageScore};
use stereoflow::io::{self, DispFormat, DisparityMap, RgbImage};
use stereoflow::outputs::depth::{self, Camera, CloudOptions};

// Large blocks on huge pages, as in the command line (crates/kernels/src/alloc.rs says why).
#[global_allocator]
static ALLOC: stereoflow::kernels::alloc::HugePageAlloc = stereoflow::kernels::alloc::HugePageAlloc;

/// The CLI's one-line message; a file that cannot be read or written is an `OSError`, any
/// other problem a `ValueError`.
fn py_err(e: anyhow::Error) -> PyErr {
    let msg = format!("{e:#}");
    if e.chain()
        .any(|c| c.downcast_ref::<std::io::Error>().is_some())
    {
        PyOSError::new_err(msg)
    } else {
        PyValueError::new_err(msg)
    }
}

fn value_err(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

/// A numpy array of any of `u8`, `u16`, `f32`, `f64` as an f64 view's values with its shape.
enum Numbers<'py> {
    U8(PyReadonlyArrayDyn<'py, u8>),
    U16(PyReadonlyArrayDyn<'py, u16>),
    F32(PyReadonlyArrayDyn<'py, f32>),
    F64(PyReadonlyArrayDyn<'py, f64>),
    Bool(PyReadonlyArrayDyn<'py, bool>),
}

impl<'py> Numbers<'py> {
    fn of(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Self> {
        if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<u8>>() {
            return Ok(Numbers::U8(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<u16>>() {
            return Ok(Numbers::U16(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<f32>>() {
            return Ok(Numbers::F32(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<f64>>() {
            return Ok(Numbers::F64(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<bool>>() {
            return Ok(Numbers::Bool(a));
        }
        Err(value_err(format!(
            "{what}: expected a numpy array of uint8, uint16, float32 or float64"
        )))
    }

    fn shape(&self) -> Vec<usize> {
        match self {
            Numbers::U8(a) => a.shape().to_vec(),
            Numbers::U16(a) => a.shape().to_vec(),
            Numbers::F32(a) => a.shape().to_vec(),
            Numbers::F64(a) => a.shape().to_vec(),
            Numbers::Bool(a) => a.shape().to_vec(),
        }
    }

    /// Every value in C order (any strides), through `f`.
    fn values(&self, u16_scale: f32) -> Vec<f32> {
        fn all<T: Copy>(v: ArrayViewD<T>, f: impl Fn(T) -> f32) -> Vec<f32> {
            // A C-contiguous array is one slice: a straight loop the compiler vectorises.
            match v.as_slice() {
                Some(s) => s.iter().map(|&x| f(x)).collect(),
                None => v.iter().map(|&x| f(x)).collect(),
            }
        }
        match self {
            Numbers::U8(a) => all(a.as_array(), |x| x as f32),
            Numbers::U16(a) => all(a.as_array(), |x| x as f32 * u16_scale),
            Numbers::F32(a) => all(a.as_array(), |x| x),
            Numbers::F64(a) => all(a.as_array(), |x| x as f32),
            Numbers::Bool(a) => all(a.as_array(), |x| if x { 255.0 } else { 0.0 }),
        }
    }
}

/// `(width, height)` of an H x W (x C) shape, checked against the tool's size limits.
fn size_of(shape: &[usize], what: &str) -> PyResult<(usize, usize)> {
    let (h, w) = match shape {
        [h, w] | [h, w, _] => (*h, *w),
        _ => {
            return Err(value_err(format!(
                "{what}: expected an H x W or H x W x C array, got shape {shape:?}"
            )))
        }
    };
    io::limits::check_pixels(w as u64, h as u64, what).map_err(py_err)?;
    Ok((w, h))
}

/// An image given as a path (PNG or JPEG, read as the CLI reads it) or an array: H x W
/// (gray) or H x W x 3/4 (RGB, alpha dropped); uint8 as is, uint16 / 257 as the reader
/// scales 16-bit files, floats taken as 0..255.
fn image_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<RgbImage> {
    if let Some(path) = path_arg(obj)? {
        return io::read_rgb(&path).map_err(py_err);
    }
    let a = Numbers::of(obj, what)?;
    let shape = a.shape();
    let (w, h) = size_of(&shape, what)?;
    let channels = if shape.len() == 2 { 1 } else { shape[2] };
    if !matches!(channels, 1 | 3 | 4) {
        return Err(value_err(format!(
            "{what}: {channels} channels; expected 1 (gray), 3 (RGB) or 4 (RGBA)"
        )));
    }
    let v = a.values(1.0 / 257.0);
    let mut data = Vec::with_capacity(w * h * 3);
    for px in v.chunks_exact(channels) {
        match channels {
            1 => data.extend([px[0]; 3]),
            _ => data.extend_from_slice(&px[..3]),
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// A str or os.PathLike as the path of an existing file (FileNotFoundError otherwise);
/// None for anything else.
fn path_arg(obj: &Bound<'_, PyAny>) -> PyResult<Option<PathBuf>> {
    let is_path = obj.is_instance_of::<pyo3::types::PyString>() || obj.hasattr("__fspath__")?;
    if !is_path {
        return Ok(None);
    }
    let path = obj.extract::<PathBuf>()?;
    existing(&path)?;
    Ok(Some(path))
}

fn existing(path: &Path) -> PyResult<()> {
    if path.exists() {
        Ok(())
    } else {
        Err(PyFileNotFoundError::new_err(format!(
            "{}: file not found",
            path.display()
        )))
    }
}

/// A disparity (or depth, or spread) map: an H x W float array, or a path any reader takes.
fn map_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<DisparityMap> {
    if let Some(path) = path_arg(obj)? {
        return io::read_disparity(&path).map_err(py_err);
    }
    let a = Numbers::of(obj, what)?;
    let shape = a.shape();
    if shape.len() != 2 {
        return Err(value_err(format!(
            "{what}: expected an H x W array, got shape {shape:?}"
        )));
    }
    let (w, h) = size_of(&shape, what)?;
    Ok(DisparityMap::new(w, h, a.values(1.0)))
}

/// An H x W uint8 (or bool) mask at `size`.
fn mask_arg(obj: &Bound<'_, PyAny>, what: &str, size: (usize, usize)) -> PyResult<Vec<u8>> {
    let a = Numbers::of(obj, what)?;
    let shape = a.shape();
    if shape != [size.1, size.0] {
        return Err(value_err(format!(
            "{what}: shape {shape:?}, the ground truth is {}x{} (H x W {:?})",
            size.0,
            size.1,
            [size.1, size.0]
        )));
    }
    Ok(a.values(1.0)
        .iter()
        .map(|&v| v.clamp(0.0, 255.0) as u8)
        .collect())
}

fn to_numpy<'py>(py: Python<'py>, m: DisparityMap) -> PyResult<Bound<'py, PyAny>> {
    let a = Array2::from_shape_vec((m.height, m.width), m.data)
        .map_err(|e| value_err(format!("internal shape error: {e}")))?;
    Ok(a.into_pyarray(py).into_any())
}

fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (v.to_string(),))
}

/// The stereo model: the built-in one (weights=None) or a converted safetensors file.
#[pyclass(module = "stereoflow", frozen)]
struct Model {
    engine: Mutex<Engine>,
    defaults: ([usize; 2], usize),
    pool: rayon::ThreadPool,
    budget: Budget,
}

#[pymethods]
impl Model {
    #[new]
    #[pyo3(signature = (weights=None, device="cpu", threads=None, precision="f32", max_disp=None, max_memory=None))]
    fn new(
        py: Python<'_>,
        weights: Option<PathBuf>,
        device: &str,
        threads: Option<usize>,
        precision: &str,
        max_disp: Option<usize>,
        max_memory: Option<u64>,
    ) -> PyResult<Self> {
        if device != "cpu" {
            return Err(value_err(format!(
                "device {device:?}: the Python package runs on the CPU (for CUDA, the command line built with --features cuda)"
            )));
        }
        let precision = match precision {
            "f32" => stereoflow::kernels::Precision::F32,
            "bf16" => stereoflow::kernels::Precision::Bf16,
            p => {
                return Err(value_err(format!(
                    "precision {p:?}: expected \"f32\" or \"bf16\""
                )))
            }
        };
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = match threads {
            Some(0) => return Err(value_err("threads must be at least 1".into())),
            Some(n) => n.min(cores),
            None => cores,
        };
        stereoflow::kernels::keep_candle_on_the_pool();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .stack_size(8 << 20)
            .build()
            .map_err(|e| value_err(format!("cannot start the thread pool: {e}")))?;
        let spec = EngineSpec {
            weights: weights.map_or(WeightsSource::BuiltIn, WeightsSource::File),
            device: candle_core::Device::Cpu,
            noise: NoiseSource::Seed(0),
            max_disp,
            iters: None,
            steps: None,
            no_dit: false,
            no_final_dit: false,
            stage1_only: false,
            precision,
        };
        let engine = py.detach(|| pool.install(|| spec.load())).map_err(py_err)?;
        let defaults = (engine.opts.iters, engine.opts.steps);
        Ok(Model {
            engine: Mutex::new(engine),
            defaults,
            pool,
            budget: Budget::new(max_memory).map_err(py_err)?,
        })
    }

    /// The disparity of a rectified pair (H x W float32, in pixels of the left image); with
    /// samples > 1 the tuple (mean, std) over that many sampler runs; with confidence=True
    /// the left-right confidence (H x W, 0..1) is appended: (disparity, confidence) or
    /// (mean, std, confidence).
    #[pyo3(signature = (left, right, *, iters=None, steps=None, seed=0, scale=1.0, samples=1, confidence=false))]
    #[allow(clippy::too_many_arguments)]
    fn infer<'py>(
        &self,
        py: Python<'py>,
        left: &Bound<'py, PyAny>,
        right: &Bound<'py, PyAny>,
        iters: Option<(usize, usize)>,
        steps: Option<usize>,
        seed: u32,
        scale: f64,
        samples: usize,
        confidence: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let l = image_arg(left, "left")?;
        let r = image_arg(right, "right")?;
        if (l.width, l.height) != (r.width, r.height) {
            return Err(value_err(format!(
                "right: size {}x{} does not match left ({}x{})",
                r.width, r.height, l.width, l.height
            )));
        }
        let run = PairRun::new(scale, samples, Reduce::Mean, confidence)
            .map_err(|e| value_err(e.to_string()))?;
        let iters = iters.map_or(self.defaults.0, |(a, b)| [a, b]);
        let steps = steps.unwrap_or(self.defaults.1);
        check_schedule(Some(iters), Some(steps)).map_err(|e| value_err(e.to_string()))?;
        let maps = py
            .detach(|| -> anyhow::Result<PairMaps> {
                let mut engine = self
                    .engine
                    .lock()
                    .map_err(|_| anyhow::anyhow!("the model is unusable after an earlier panic"))?;
                engine.opts.iters = iters;
                engine.opts.steps = steps;
                engine.set_seed(seed);
                run.check(
                    &self.budget,
                    &engine,
                    (l.width, l.height),
                    Path::new("left"),
                )?;
                self.pool
                    .install(|| run_pair(&engine, l, r, &run, &mut StageTimes::default()))
            })
            .map_err(py_err)?;
        let mut items = vec![to_numpy(py, maps.disparity)?];
        for m in [maps.std, maps.confidence].into_iter().flatten() {
            items.push(to_numpy(py, m)?);
        }
        if items.len() == 1 {
            return Ok(items.remove(0));
        }
        Ok(PyTuple::new(py, items)?.into_any())
    }

    /// The config's name (stereoflow-cpu for the built-in model).
    #[getter]
    fn config(&self) -> PyResult<String> {
        let engine = self
            .engine
            .lock()
            .map_err(|_| value_err("the model is unusable after an earlier panic".into()))?;
        Ok(engine.model.config().name.clone())
    }
}

/// The protocol of `dataset` named `protocol` (official or a paper's), with Middlebury's
/// resolution (`split`: F, H or Q) and optional thresholds.
fn protocol_of(
    dataset: &str,
    protocol: &str,
    split: &str,
    thresholds: Option<Vec<f32>>,
) -> anyhow::Result<(DatasetKind, Protocol, u32)> {
    let kind = DatasetKind::parse(dataset)?;
    let which = ProtocolName::parse(protocol)?;
    let letter = split
        .trim_start_matches("training")
        .trim_start_matches("test");
    let factor = if kind == DatasetKind::Middlebury {
        middlebury::split_factor(letter)?
    } else {
        1
    };
    let mut p = Protocol::new(kind, which, factor)?;
    if let Some(t) = thresholds {
        if t.is_empty() || t.iter().any(|v| !v.is_finite() || *v < 0.0) {
            anyhow::bail!("thresholds: expected non-negative numbers, e.g. [1, 2, 3]");
        }
        p = p.with_thresholds(t);
    }
    Ok((kind, p, factor))
}

/// Accumulates frames exactly as `stereoflow eval` pools them; `result()` is the
/// `eval --json` document of the frames added.
#[pyclass(module = "stereoflow", frozen)]
struct Evaluator {
    kind: DatasetKind,
    protocol: Protocol,
    split_factor: u32,
    images: Mutex<Vec<ImageScore>>,
}

#[pymethods]
impl Evaluator {
    #[new]
    #[pyo3(signature = (dataset="kitti2015", protocol="official", *, split="F", thresholds=None))]
    fn new(
        dataset: &str,
        protocol: &str,
        split: &str,
        thresholds: Option<Vec<f32>>,
    ) -> PyResult<Self> {
        let (kind, protocol, split_factor) =
            protocol_of(dataset, protocol, split, thresholds).map_err(py_err)?;
        Ok(Evaluator {
            kind,
            protocol,
            split_factor,
            images: Mutex::new(Vec::new()),
        })
    }

    /// Scores one frame and keeps it for `result()`; returns its metrics per mask
    /// (`{"all": {...}, "noc": {...}}`, the frame's entry of `eval --json`'s images).
    #[pyo3(signature = (pred, gt, *, gt_noc=None, mask=None, obj_map=None, ndisp=None, isint=false, std=None, confidence=None, id=None))]
    #[allow(clippy::too_many_arguments)]
    fn add<'py>(
        &self,
        py: Python<'py>,
        pred: &Bound<'py, PyAny>,
        gt: &Bound<'py, PyAny>,
        gt_noc: Option<&Bound<'py, PyAny>>,
        mask: Option<&Bound<'py, PyAny>>,
        obj_map: Option<&Bound<'py, PyAny>>,
        ndisp: Option<f32>,
        isint: bool,
        std: Option<&Bound<'py, PyAny>>,
        confidence: Option<&Bound<'py, PyAny>>,
        id: Option<String>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let pred = map_arg(pred, "pred")?;
        let mut frame = Frame::new(map_arg(gt, "gt")?);
        let size = frame.gt.size();
        frame.gt_noc = gt_noc.map(|m| map_arg(m, "gt_noc")).transpose()?;
        frame.mask_noc = mask.map(|m| mask_arg(m, "mask", size)).transpose()?;
        frame.obj_map = obj_map.map(|m| mask_arg(m, "obj_map", size)).transpose()?;
        frame.ndisp = ndisp;
        frame.isint = isint;
        let mut rankings = Vec::new();
        for (kind, map, name) in [
            (RankingKind::Spread, std, "std"),
            (RankingKind::Confidence, confidence, "confidence"),
        ] {
            if let Some(m) = map {
                rankings.push(Ranking {
                    kind,
                    map: map_arg(m, name)?,
                    path: PathBuf::from(name),
                });
            }
        }
        let mut images = self
            .images
            .lock()
            .map_err(|_| value_err("the evaluator is unusable after an earlier panic".into()))?;
        let index = images.len();
        let id = id.unwrap_or_else(|| format!("{index:06}"));
        let protocol = &self.protocol;
        let (mut score, _) = py
            .detach(|| {
                score_frame(
                    &frame,
                    pred,
                    Path::new("pred"),
                    Path::new("gt"),
                    protocol,
                    false,
                    rankings,
                )
            })
            .map_err(py_err)?;
        score.id = id;
        score.index = index;
        let one = report_of(self.kind, protocol, vec![score.clone()], self.split_factor);
        images.push(score);
        let mut entry = to_json(&one)["images"][0].clone();
        if let Some(o) = entry.as_object_mut() {
            o.remove("id");
        }
        json_to_py(py, &entry)
    }

    /// The `eval --json` document of every frame added, pooled as eval pools them.
    fn result<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let images = self
            .images
            .lock()
            .map_err(|_| value_err("the evaluator is unusable after an earlier panic".into()))?
            .clone();
        if images.is_empty() {
            return Err(value_err("no frame added".into()));
        }
        let report = report_of(self.kind, &self.protocol, images, self.split_factor);
        json_to_py(py, &to_json(&report))
    }

    fn __len__(&self) -> usize {
        self.images.lock().map_or(0, |v| v.len())
    }
}

fn report_of(
    kind: DatasetKind,
    protocol: &Protocol,
    images: Vec<ImageScore>,
    split_factor: u32,
) -> stereoflow::evaluation::scores::Report {
    let n = images.len();
    assemble(
        kind,
        protocol.clone(),
        Vec::new(),
        images,
        Vec::new(),
        None,
        n,
        split_factor,
        String::new(),
    )
}

/// One frame's metrics per mask under a benchmark's protocol, as `eval --json` reports
/// the frame.
#[pyfunction]
#[pyo3(signature = (pred, gt, *, dataset="kitti2015", protocol="official", split="F", thresholds=None, gt_noc=None, mask=None, obj_map=None, ndisp=None, isint=false, std=None, confidence=None))]
#[allow(clippy::too_many_arguments)]
fn metrics<'py>(
    py: Python<'py>,
    pred: &Bound<'py, PyAny>,
    gt: &Bound<'py, PyAny>,
    dataset: &str,
    protocol: &str,
    split: &str,
    thresholds: Option<Vec<f32>>,
    gt_noc: Option<&Bound<'py, PyAny>>,
    mask: Option<&Bound<'py, PyAny>>,
    obj_map: Option<&Bound<'py, PyAny>>,
    ndisp: Option<f32>,
    isint: bool,
    std: Option<&Bound<'py, PyAny>>,
    confidence: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let e = Evaluator::new(dataset, protocol, split, thresholds)?;
    e.add(
        py, pred, gt, gt_noc, mask, obj_map, ndisp, isint, std, confidence, None,
    )
}

/// `stereoflow eval` on a benchmark folder and stored predictions: the `eval --json`
/// document.
#[pyfunction]
#[pyo3(signature = (dataset, root, pred_dir, *, protocol="official", split=None, subset=None, render_pass=None, thresholds=None, skip_missing=false))]
#[allow(clippy::too_many_arguments)]
fn evaluate<'py>(
    py: Python<'py>,
    dataset: &str,
    root: PathBuf,
    pred_dir: PathBuf,
    protocol: &str,
    split: Option<String>,
    subset: Option<String>,
    render_pass: Option<String>,
    thresholds: Option<Vec<f32>>,
    skip_missing: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let job = EvalJob {
        kind: DatasetKind::parse(dataset).map_err(py_err)?,
        spec: DatasetSpec {
            root,
            split,
            subset,
            pass: render_pass,
            ..Default::default()
        },
        protocol: ProtocolName::parse(protocol).map_err(py_err)?,
        thresholds,
        pred_dir,
        model: None,
        save_dir: None,
        skip_missing,
        shard: None,
        result_files: Vec::new(),
        error_maps: None,
        report_dir: None,
        progress: false,
    };
    let report = py.detach(|| stereoflow::eval::run(&job)).map_err(py_err)?;
    json_to_py(py, &to_json(&report))
}

/// The names of the protocols per dataset.
#[pyfunction]
fn protocols() -> Vec<&'static str> {
    ProtocolName::names()
}

/// A disparity map (PFM, EXR, KITTI PNG16, NPY) as an H x W float32 array; invalid
/// pixels are +inf (KITTI's 0, PFM's inf).
#[pyfunction]
fn read_disparity<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    existing(&path)?;
    let m = py.detach(|| io::read_disparity(&path)).map_err(py_err)?;
    to_numpy(py, m)
}

/// An image as the model takes it: H x W x 3 float32 in 0..255 (gray replicated, alpha
/// dropped, 16-bit values / 257), read as `infer` reads it.
#[pyfunction]
fn read_image<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    existing(&path)?;
    let img = py.detach(|| io::read_rgb(&path)).map_err(py_err)?;
    let a = Array3::from_shape_vec((img.height, img.width, 3), img.data)
        .map_err(|e| value_err(format!("internal shape error: {e}")))?;
    Ok(a.into_pyarray(py).into_any())
}

/// Writes an H x W map atomically, the format from the extension: .pfm, .exr, .png
/// (KITTI uint16), .npy.
#[pyfunction]
fn write_disparity(py: Python<'_>, path: PathBuf, array: &Bound<'_, PyAny>) -> PyResult<()> {
    let m = map_arg(array, "array")?;
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let format = match ext.as_str() {
        "pfm" => DispFormat::Pfm,
        "exr" => DispFormat::Exr,
        "png" => DispFormat::Png16,
        "npy" => DispFormat::Npy,
        _ => {
            return Err(value_err(format!(
                "{}: unknown disparity format (expected .pfm, .exr, .png or .npy)",
                path.display()
            )))
        }
    };
    py.detach(|| io::write_disparity(&path, &m, format, Default::default()))
        .map_err(py_err)
}

/// A calibration given as a path (Middlebury calib.txt, KITTI, or the plain K + baseline
/// file, parsed as the CLI parses them).
fn camera_arg(calib: &Bound<'_, PyAny>) -> PyResult<Camera> {
    match path_arg(calib)? {
        Some(p) => Camera::read(&p).map_err(py_err),
        None => Err(value_err(
            "calib: expected the path of a calibration file".into(),
        )),
    }
}

/// Depth in metres (z = fx * B / (d + doffs), +inf where d + doffs <= 0).
#[pyfunction]
fn depth_from_disparity<'py>(
    py: Python<'py>,
    disparity: &Bound<'py, PyAny>,
    calib: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let d = map_arg(disparity, "disparity")?;
    let cam = camera_arg(calib)?;
    to_numpy(py, py.detach(|| depth::depth_map(&d, &cam)))
}

/// The coloured point cloud `infer --format ply` writes: (points N x 3 float32 in metres,
/// OpenCV's camera frame; colours N x 3 uint8).
#[pyfunction]
#[pyo3(signature = (disparity, image, calib, *, z_far=None, flying_pixels=1.0))]
fn point_cloud<'py>(
    py: Python<'py>,
    disparity: &Bound<'py, PyAny>,
    image: &Bound<'py, PyAny>,
    calib: &Bound<'py, PyAny>,
    z_far: Option<f32>,
    flying_pixels: f32,
) -> PyResult<Bound<'py, PyTuple>> {
    let d = map_arg(disparity, "disparity")?;
    let img = image_arg(image, "image")?;
    if (img.width, img.height) != d.size() {
        return Err(value_err("image: not the disparity's size".into()));
    }
    if z_far.is_some_and(|z| !(z.is_finite() && z > 0.0))
        || !(flying_pixels.is_finite() && flying_pixels >= 0.0)
    {
        return Err(value_err(
            "z_far must be positive, flying_pixels 0 or positive".into(),
        ));
    }
    let cam = camera_arg(calib)?;
    let opts = CloudOptions {
        z_far,
        flying_px: flying_pixels,
    };
    let pts = py.detach(|| depth::point_cloud(&d, &cam, &img, &opts));
    let n = pts.len();
    let xyz: Vec<f32> = pts.iter().flat_map(|p| p.xyz).collect();
    let rgb: Vec<u8> = pts.iter().flat_map(|p| p.rgb).collect();
    let xyz = Array2::from_shape_vec((n, 3), xyz).map_err(|e| value_err(e.to_string()))?;
    let rgb = Array2::from_shape_vec((n, 3), rgb).map_err(|e| value_err(e.to_string()))?;
    PyTuple::new(
        py,
        [
            xyz.into_pyarray(py).into_any(),
            rgb.into_pyarray(py).into_any(),
        ],
    )
}

#[pymodule]
fn _stereoflow(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Model>()?;
    m.add_class::<Evaluator>()?;
    m.add_function(wrap_pyfunction!(metrics, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(protocols, m)?)?;
    m.add_function(wrap_pyfunction!(read_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(write_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(depth_from_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(point_cloud, m)?)?;
    Ok(())
}
