//! CPU compute: the engine's own kernels, as candle CustomOps. Each has one entry
//! point that picks the kernel on the CPU for f32 and falls back to candle's
//! op elsewhere (CUDA, other dtypes), so call sites never choose.
//!
//! conv2d: candle 0.11 builds a column buffer per 512-pixel tile with a
//! scalar gather (about 45% of the engine's cycles, candle-notes.md). Here a
//! convolution is one GEMM per kernel tap over shifted views of the padded
//! input, accumulated in place, with no column buffer:
//! - the input is copied once into s x s zero-padded phase planes (s the
//!   stride; for s = 1 that is just the padded input), so that tap (ky, kx)
//!   reads plane (ky % s, kx % s) at a fixed offset;
//! - output pixel (oy, ox) is computed at column oy * Wq + ox of a "wide" map
//!   whose rows have the plane's width Wq, so each tap's input is a plain
//!   (Cin x Hout*Wq) matrix with unit column stride inside the plane: the
//!   GEMM reads it in place;
//! - a block of those columns accumulates in a buffer of its own that starts as
//!   the bias, each tap adding W[:, :, ky, kx] x its slice of that matrix; the
//!   block then writes its valid columns (not the Wq - Wout extra ones per row)
//!   to the output, ReLU applied when asked;
//! - large maps go a band of output rows at a time, each band's planes copied
//!   from the input rows it reads: nothing image-sized is held but the output.
//!
//! conv_transpose2d: candle's is a direct loop, one dot product per output.
//! Here it is one GEMM, W^T (Cout*kh*kw x Cin) x X (Cin x H*W), then each
//! column's kh x kw block is added into the output at its stride (col2im),
//! in parallel over output channels.
//!
//! corr_sample: the stage-2 correlation lookup computed at the looked-up
//! positions (RAFT-Stereo's alternate correlation): dot products of a left
//! feature with the two right features around each tap, so no (H, W, W')
//! volume is stored. Its pyramid levels are the right features pooled along
//! x, which equals pooling the volume (the correlation is linear in them).
//!
//! sample1d: the 1D linear sampling behind every lookup and the warp, in one
//! pass (candle's composition makes a dozen temporaries and two gathers).
//!
//! attention: per head and block of query rows, the scores, their softmax and
//! the product with the values in one task, the scores never leaving the cache
//! (the composition wrote and reread an L x L matrix per head: 35 GFLOP/s on
//! the StereoDiTs' 32-wide heads at 960x540).

// Numeric loops index several parallel buffers by one counter, and the entry points take
// shapes as plain scalars: both read better as they are.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

pub mod alloc;
pub mod amx;
mod box_filter;
pub mod common;
pub mod direct;
pub mod fastmath;
pub mod fused;
pub mod matmul;
pub mod movement;
pub mod testing;
pub mod winograd;

use crate::box_filter::{band_rows, box_mean_band, box_mean_plane, par_bands, BAND_ROWS};
use crate::matmul::{matmul, MatRef, Parallelism};
use crate::winograd::WinogradWeights;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Tensor,
};
use common::{
    cpu_f32, cpu_storage, f32_input_mut, f32_inputs, output_channel_part, output_runs,
    whole_rounds, Io, SendPtr, TASKS_PER_THREAD,
};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// How the CPU kernels' matrix products round their inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// f32 throughout (the default; the parity tests' path).
    F32,
    /// Convolutions and linear layers take bf16 inputs with f32 sums, on AMX
    /// (amx.rs); everything else stays f32.
    Bf16,
}

/// The process-wide precision, like PyTorch's `set_float32_matmul_precision`:
/// a property of the run (`--precision`), not of a layer.
static BF16: AtomicBool = AtomicBool::new(false);

/// Whether 3x3 stride-1 f32 convolutions may run Winograd F(4x4, 3x3) (the default); off,
/// they run the per-tap GEMMs, as `examples/bench_ops` does to compare the two.
static WINOGRAD: AtomicBool = AtomicBool::new(true);

pub fn set_winograd(enabled: bool) {
    WINOGRAD.store(enabled, Ordering::Relaxed);
}

/// Sets the precision of every later convolution and linear layer on the CPU.
/// bf16 needs AMX (Intel Xeon 4th generation or later): without it, an error.
pub fn set_precision(precision: Precision) -> Result<()> {
    if precision == Precision::Bf16 && !crate::amx::available() {
        candle_core::bail!("--precision bf16 needs a CPU with AMX (AMX-BF16 and AMX-TILE, Intel Xeon 4th generation or later), which this one lacks");
    }
    BF16.store(precision == Precision::Bf16, Ordering::Relaxed);
    Ok(())
}

pub fn precision() -> Precision {
    if BF16.load(Ordering::Relaxed) {
        Precision::Bf16
    } else {
        Precision::F32
    }
}

/// conv2d of x (N, Cin, H, W) with w (Cout, Cin, kh, kw), square padding and
/// stride, dilation 1, one group; `bias` (Cout) is added.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    conv2d_act(x, w, bias, padding, stride, false)
}

/// conv2d, then ReLU when `relu`: on the CPU applied as the output is written.
pub fn conv2d_act(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
    relu: bool,
) -> Result<Tensor> {
    conv2d_with(x, w, bias, padding, stride, relu, None)
}

/// Where a convolution layer keeps its weights made into the layouts its kernels read, each
/// built on first use: tap-major for the f32 per-tap GEMMs, AMX's for bf16 mode. Made per
/// call, the tap-major copy was a serial pass over the weights on every GRU iteration
/// (4-5 % of the busy thread's time in stage 2, the other thread idle meanwhile); kept,
/// it costs one more copy of those weights (stereoflow-s: 73 MB).
#[derive(Clone, Default)]
pub struct ConvCache {
    tap_major: std::sync::OnceLock<std::sync::Arc<TapMajor>>,
    winograd: std::sync::OnceLock<std::sync::Arc<WinogradWeights>>,
    amx: std::sync::OnceLock<std::sync::Arc<crate::amx::ConvWeights>>,
}

/// Conv weights (Cout, Cin, kh, kw) reordered tap-major, (kh*kw) x Cout x Cin: each tap's
/// matrix contiguous, so the GEMM's packing of it is a copy.
pub struct TapMajor {
    shape: (usize, usize, usize, usize),
    values: Vec<f32>,
}

impl TapMajor {
    fn new(raw: &[f32], shape: (usize, usize, usize, usize)) -> Self {
        let (cout, cin, kh, kw) = shape;
        let (taps, matrix) = (kh * kw, cout * cin);
        assert_eq!(
            raw.len(),
            taps * matrix,
            "TapMajor: weights do not have shape {shape:?}"
        );
        // Entry t * matrix + oc is stored weight oc * taps + t (oc = o * cin + c).
        let values = crate::fastmath::par_filled(raw.len(), 1 << 14, |chunk, dst| {
            for (i, v) in dst.iter_mut().enumerate() {
                let j = (chunk << 14) + i;
                *v = raw[(j % matrix) * taps + j / matrix];
            }
        });
        TapMajor { shape, values }
    }
}

/// How [`conv_taps_io`] runs a convolution, and which layout of the weights it reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ConvPath {
    /// Few output channels: taps accumulated in registers (`crate::direct`), weights packed per call.
    Direct,
    /// Few input channels: one GEMM per block over its gathered taps, weights as stored.
    Gathered,
    /// One GEMM per tap over tap-major weights ([`TapMajor`]).
    TapGemm,
    /// 3x3 stride 1 by Winograd F(4x4, 3x3) over transformed weights ([`WinogradWeights`]).
    Winograd,
}

fn conv_path(cout: usize, cin: usize, (kh, kw): (usize, usize), stride: usize) -> ConvPath {
    if (kh, kw, stride) == (3, 3, 1)
        && crate::winograd::worth_it(cin, cout)
        && WINOGRAD.load(Ordering::Relaxed)
    {
        ConvPath::Winograd
    } else if cout < DIRECT_BELOW_COUT && cin * kh * kw <= DIRECT_MAX_INPUTS {
        ConvPath::Direct
    } else if cin < GATHER_BELOW_CIN {
        ConvPath::Gathered
    } else {
        ConvPath::TapGemm
    }
}

/// A layer's f32 weights in the layout of its convolution's path (made once, cached).
#[derive(Clone)]
enum F32Weights {
    TapMajor(std::sync::Arc<TapMajor>),
    Winograd(std::sync::Arc<WinogradWeights>),
}

impl F32Weights {
    /// The values, when they are those `path` reads for weights of `shape` (else None: made per call).
    fn values_for(
        this: &Option<Self>,
        path: ConvPath,
        shape: (usize, usize, usize, usize),
    ) -> Option<&[f32]> {
        match (this.as_ref()?, path) {
            (F32Weights::TapMajor(t), ConvPath::TapGemm) if t.shape == shape => Some(&t.values),
            (F32Weights::Winograd(u), ConvPath::Winograd) if u.shape() == shape => Some(u.values()),
            _ => None,
        }
    }
}

/// The layer's cached value in `cell`, made by `make` on first use; an error if the cached
/// value has another shape than `shape` (a cache shared by two weight tensors).
fn cached<T>(
    cell: &std::sync::OnceLock<std::sync::Arc<T>>,
    w: &Tensor,
    shape: (usize, usize, usize, usize),
    make: impl FnOnce(&[f32]) -> T,
    shape_of: impl Fn(&T) -> (usize, usize, usize, usize),
) -> Result<std::sync::Arc<T>> {
    let made = match cell.get() {
        Some(made) => made.clone(),
        None => {
            // Read in place (to_vec1 would copy the weights on this thread first).
            let w = w.contiguous()?;
            let (storage, layout) = w.storage_and_layout();
            let [values] = f32_inputs("conv2d", [(cpu_storage("conv2d", &storage)?, layout)])?;
            cell.get_or_init(|| std::sync::Arc::new(make(values)))
                .clone()
        }
    };
    if shape_of(&made) != shape {
        candle_core::bail!("conv2d: cached weights {:?} are not those of {shape:?} (one ConvCache per weight tensor)", shape_of(&made));
    }
    Ok(made)
}

/// The layer's f32 weights in its path's layout (made on first use) when the layer keeps a
/// cache and the path reads such a layout; None otherwise (made per call, or not needed).
fn f32_weights_cached(
    cache: Option<&ConvCache>,
    w: &Tensor,
    shape: (usize, usize, usize, usize),
    stride: usize,
) -> Result<Option<F32Weights>> {
    let (cout, cin, kh, kw) = shape;
    let Some(cache) = cache else { return Ok(None) };
    Ok(match conv_path(cout, cin, (kh, kw), stride) {
        _ if (kh, kw) == (1, 1) => None,
        ConvPath::TapGemm => Some(F32Weights::TapMajor(cached(
            &cache.tap_major,
            w,
            shape,
            |v| TapMajor::new(v, shape),
            |m| m.shape,
        )?)),
        ConvPath::Winograd => Some(F32Weights::Winograd(cached(
            &cache.winograd,
            w,
            shape,
            |v| WinogradWeights::new(v, shape),
            |m| m.shape(),
        )?)),
        ConvPath::Direct | ConvPath::Gathered => None,
    })
}

/// Bytes of the copy of a convolution's weights of `shape` (cout, cin, kh, kw) that its
/// layer keeps in its f32 path's layout once run at stride 1: tap-major (as many floats as
/// the weights) or Winograd's (36 per channel pair, 4x the weights); none for 1x1 kernels
/// and the direct and gathered paths. The memory guard counts it beside the weights; a
/// strided layer keeps at most this (never Winograd's).
pub fn prepared_weight_bytes((cout, cin, kh, kw): (usize, usize, usize, usize)) -> u64 {
    if (kh, kw) == (1, 1) {
        return 0;
    }
    let floats = match conv_path(cout, cin, (kh, kw), 1) {
        ConvPath::TapGemm => cout * cin * kh * kw,
        ConvPath::Winograd => crate::winograd::POINTS * cout * cin,
        ConvPath::Direct | ConvPath::Gathered => 0,
    };
    floats as u64 * 4
}

/// Makes candle's element-wise ops run on the thread that calls them. candle-core 0.11
/// splits those over tensors of 64k values or more across a barrier pool of its own
/// (threads - 1 workers, each spinning 25k rounds after every op), beside the rayon pool
/// that --threads sizes: n - 1 threads more than asked for, and with 2 threads 2 % of the
/// run's CPU time spent spinning (perf, stereoflow-s 512x256). Those ops are 0.4 % of the
/// work. Call before any candle op (the pool starts on first use); a CANDLE_NUM_THREADS
/// the user set is kept.
pub fn keep_candle_on_the_pool() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// conv2d_act; in bf16 mode with the weights made once into `cache` (the same `w` on every
/// call) instead of on every call.
pub fn conv2d_with(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
    relu: bool,
    cache: Option<&ConvCache>,
) -> Result<Tensor> {
    let fast =
        x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32 && stride > 0;
    if !fast {
        let y = plus_bias(x.conv2d(w, padding, stride, 1, 1)?, bias)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let (cout, cin) = (w.dim(0)?, w.dim(1)?);
    // AMX pads channels to whole tiles (16 / 32): below 16 on either side that waste, and the
    // bf16 copy of the input, cost more than the f32 GEMMs save. A 1x1 convolution reads
    // each input value once: the copy into bf16 planes costs what AMX saves (bench_ops: 40 vs
    // 34 ms for 256->256 at 144x240), so it stays one f32 GEMM.
    let (kh, kw) = (w.dim(2)?, w.dim(3)?);
    let bf16 = precision() == Precision::Bf16
        && cin >= AMX_MIN_CHANNELS
        && cout >= AMX_MIN_CHANNELS
        && kh * kw > 1;
    let shape = w.dims4()?;
    let (prepared, f32_weights) = match cache {
        Some(cache) if bf16 => (
            Some(cached(
                &cache.amx,
                w,
                shape,
                |v| crate::amx::ConvWeights::new(v, shape),
                |m| m.shape(),
            )?),
            None,
        ),
        _ => (None, f32_weights_cached(cache, w, shape, stride)?),
    };
    let bias = bias_or_zeros(bias, cout, w)?;
    x.contiguous()?.apply_op3_no_bwd(
        &w.contiguous()?,
        &bias,
        &TapGemmConv {
            padding,
            stride,
            weight_shape: shape,
            bf16,
            prepared,
            f32_weights,
            relu,
        },
    )
}

/// conv2d_act written over x itself: for a same-shaped convolution (stride 1, Cout = Cin,
/// odd square kernel, padding (k - 1) / 2) of an x no one else holds (a convolution's fresh
/// output), on the CPU in f32; elsewhere (and in bf16 mode) the usual new output. At full
/// resolution this saves a whole map: a residual block holds its input and one more.
pub fn conv2d_in_place(
    x: Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    relu: bool,
    cache: Option<&ConvCache>,
) -> Result<Tensor> {
    let (cout, cin, kh, kw) = w.dims4()?;
    let same_shape = cout == cin
        && kh == kw
        && kh % 2 == 1
        && padding == (kh - 1) / 2
        && x.rank() == 4
        && x.dim(1)? == cin
        && x.dim(2)? > 0
        && x.dim(3)? > 0;
    let fast = x.device().is_cpu()
        && x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && x.is_contiguous();
    if !same_shape || !fast || precision() == Precision::Bf16 || (kh, kw) == (1, 1) {
        return conv2d_with(&x, w, bias, padding, 1, relu, cache);
    }
    let shape = (cout, cin, kh, kw);
    let f32_weights = f32_weights_cached(cache, w, shape, 1)?;
    let bias = bias_or_zeros(bias, cout, w)?;
    x.inplace_op3(
        &w.contiguous()?,
        &bias,
        &InPlaceConv {
            padding,
            weight_shape: shape,
            f32_weights,
            relu,
        },
    )?;
    Ok(x)
}

/// [`conv_taps_io`] over its own input ([`conv2d_in_place`]).
struct InPlaceConv {
    padding: usize,
    weight_shape: (usize, usize, usize, usize),
    /// The weights in the path's layout, when the layer keeps them (else made per call).
    f32_weights: Option<F32Weights>,
    relu: bool,
}

impl candle_core::InplaceOp3 for InPlaceConv {
    fn name(&self) -> &'static str {
        "stereoflow-conv2d-in-place"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let [weights, bias] = f32_inputs("stereoflow-conv2d-in-place", [(s2, l2), (s3, l3)])?;
        let (n, cin, h, wd) = l1.shape().dims4()?;
        let (cout, cin_w, kh, kw) = self.weight_shape;
        if cin_w != cin
            || cout != cin
            || weights.len() != cout * cin * kh * kw
            || bias.len() != cout
            || kh % 2 == 0
            || self.padding != (kh - 1) / 2
            || kh != kw
        {
            candle_core::bail!(
                "stereoflow-conv2d-in-place: weights {:?} do not keep the shape of {cin} channels",
                self.weight_shape
            );
        }
        let x = f32_input_mut("stereoflow-conv2d-in-place", s1, l1)?;
        let path = conv_path(cout, cin, (kh, kw), 1);
        let prepared = F32Weights::values_for(&self.f32_weights, path, self.weight_shape);
        conv_taps_io(
            Io::InPlace(x),
            path,
            weights,
            prepared,
            bias,
            (n, cin, h, wd),
            (cout, kh, kw),
            self.padding,
            1,
            self.relu,
            BAND_FLOATS,
        );
        Ok(())
    }
}

/// Where a linear layer keeps its weights packed for the bf16 kernel, built on first use.
pub type PackedWeights = std::sync::OnceLock<std::sync::Arc<crate::amx::PackedB>>;

/// x (..., in) times `wt` (in, out) plus `bias` (out): a linear layer whose
/// weights are stored transposed. bf16 on AMX when that precision is set, with the
/// weights packed once into `packed` (the same `wt` on every call).
pub fn linear(
    x: &Tensor,
    wt: &Tensor,
    bias: Option<&Tensor>,
    packed: &PackedWeights,
) -> Result<Tensor> {
    let cpu_f32 = x.device().is_cpu() && x.dtype() == DType::F32 && wt.dtype() == DType::F32;
    let bf16 = precision() == Precision::Bf16 && cpu_f32;
    let rows = x.elem_count() / x.dims().last().copied().unwrap_or(1).max(1);
    if !bf16 && cpu_f32 && rows >= 2 * LINEAR_ROWS_PER_TASK && wt.rank() == 2 && wt.dim(1)? > 0 {
        let bias = bias_or_zeros(bias, wt.dim(1)?, wt)?;
        return x
            .contiguous()?
            .apply_op3_no_bwd(&wt.contiguous()?, &bias, &F32Linear);
    }
    if !bf16 {
        let y = x.broadcast_matmul(wt)?;
        return match bias {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        };
    }
    let weights = match packed.get() {
        Some(w) => w.clone(),
        None => {
            let (inner, out) = wt.dims2()?;
            let values = wt.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
            packed
                .get_or_init(|| std::sync::Arc::new(crate::amx::PackedB::new(&values, inner, out)))
                .clone()
        }
    };
    if weights.shape() != wt.dims2()? {
        candle_core::bail!("linear: packed weights {:?} are not those of {:?} (one PackedWeights per weight tensor)", weights.shape(), wt.dims());
    }
    let bias = bias_or_zeros(bias, wt.dim(1)?, wt)?;
    x.contiguous()?
        .apply_op2_no_bwd(&bias, &AmxLinear { weights })
}

/// softmax(q k^T) v of (B, H, L, D) and (B, H, Lk, D) f32 inputs (q already scaled) on the
/// CPU, a block of query rows per task with its scores kept in cache: in bf16 on AMX when
/// that precision is set and D is a multiple of 32 (amx::attention_bf16), else in f32
/// (attention_f32). None elsewhere (the caller's candle path).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Option<Tensor>> {
    let d = q.dim(3)?;
    let empty = [q.dim(2)?, d, k.dim(2)?, v.dim(3)?].contains(&0);
    if !q.device().is_cpu() || [q, k, v].iter().any(|t| t.dtype() != DType::F32) || empty {
        return Ok(None);
    }
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    let bf16 = precision() == Precision::Bf16 && d % 32 == 0 && v.dim(3)? == d;
    Ok(Some(q.apply_op3_no_bwd(&k, &v, &Attention { bf16 })?))
}

/// Bilinear resize (align_corners=True) of x (N, C, H, W) to h x w on the CPU in f32: along
/// x then y in one task per plane, each output `a * w0 + b * w1` exactly as the candle
/// composition rounds it (ops::resize_bilinear_composed), without its ten passes.
pub fn resize_bilinear(x: &Tensor, h: usize, w: usize) -> Result<Option<Tensor>> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 || h == 0 || w == 0 {
        return Ok(None);
    }
    Ok(Some(x.contiguous()?.apply_op1_no_bwd(&Resize { h, w })?))
}

/// Source taps (i0, i1) and weights (w0, w1) of 1D linear resizing with align_corners=True,
/// in PyTorch's CPU arithmetic: f32 scale (in-1)/(out-1), source o*scale, i0 = floor, i1 =
/// i0+1 except at the last input, w1 = source - i0. (Candle's resize computes the source
/// coordinate in f64, which on large maps differs from PyTorch by up to ~1e-4.)
pub fn linear_taps(input: usize, output: usize) -> (Vec<u32>, Vec<u32>, Vec<f32>, Vec<f32>) {
    let scale = if output > 1 {
        (input - 1) as f32 / (output - 1) as f32
    } else {
        0.0
    };
    let mut taps = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for o in 0..output {
        let src = scale * o as f32;
        let i0 = (src.floor() as usize).min(input - 1);
        let w1 = (src - i0 as f32).clamp(0.0, 1.0);
        let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
        taps.0.push(i0 as u32);
        taps.1.push(i1 as u32);
        taps.2.push(1.0 - w1);
        taps.3.push(w1);
    }
    taps
}

/// Linear resize of `x` along axis `dim` (2 or 3 of NCHW), align_corners=True.
struct Resize {
    h: usize,
    w: usize,
}

impl candle_core::CustomOp1 for Resize {
    fn name(&self) -> &'static str {
        "stereoflow-resize-bilinear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [x] = f32_inputs("stereoflow-resize-bilinear", [(s, l)])?;
        let (n, c, ih, iw) = l.shape().dims4()?;
        let (h, w) = (self.h, self.w);
        if ih == 0 || iw == 0 {
            candle_core::bail!("stereoflow-resize-bilinear: empty input {:?}", l.shape());
        }
        let (x0, x1, xw0, xw1) = linear_taps(iw, w);
        let (y0, y1, yw0, yw1) = linear_taps(ih, h);
        let mut out = vec![0f32; n * c * h * w];
        out.par_chunks_mut(h * w)
            .zip(x.par_chunks(ih * iw))
            .for_each_init(Vec::new, |rows: &mut Vec<f32>, (dst, src)| {
                // Along x first (skipped when the width stays), into this plane's rows.
                let rows: &[f32] = if iw == w {
                    src
                } else {
                    rows.resize(ih * w, 0.0);
                    for (row, line) in rows.chunks_exact_mut(w).zip(src.chunks_exact(iw)) {
                        for (o, v) in row.iter_mut().enumerate() {
                            *v = line[x0[o] as usize] * xw0[o] + line[x1[o] as usize] * xw1[o];
                        }
                    }
                    rows
                };
                if ih == h {
                    dst.copy_from_slice(rows);
                    return;
                }
                for (o, line) in dst.chunks_exact_mut(w).enumerate() {
                    let (a, b) = (
                        &rows[y0[o] as usize * w..][..w],
                        &rows[y1[o] as usize * w..][..w],
                    );
                    let (wa, wb) = (yw0[o], yw1[o]);
                    for ((v, &p), &q) in line.iter_mut().zip(a).zip(b) {
                        *v = p * wa + q * wb;
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, c, h, w))))
    }
}

/// Floats a task of the f32 attention holds: its scores and their softmax, each query rows
/// x keys (2 MB). Where even 16 rows of all the keys would not fit (over 16k keys: a
/// StereoDiT at full resolution), the task takes its keys a chunk at a time.
const ATTENTION_TASK_FLOATS: usize = 512 * 1024;

/// Query rows per task of the f32 attention, at most.
const ATTENTION_MAX_ROWS: usize = 128;

/// The attention op of q, k, v: one shape check, then the bf16 (AMX) or the f32 kernel.
struct Attention {
    bf16: bool,
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "stereoflow-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [q, k, v] = f32_inputs("stereoflow-attention", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (b, h, l, d) = l1.shape().dims4()?;
        let (key_b, key_heads, lk, key_d) = l2.shape().dims4()?;
        let (value_b, value_heads, value_len, dv) = l3.shape().dims4()?;
        // The bf16 kernel's tiles take values as wide as the queries.
        let fits = (key_b, key_heads, key_d) == (b, h, d)
            && (value_b, value_heads, value_len) == (b, h, lk)
            && (!self.bf16 || dv == d);
        if !fits {
            candle_core::bail!(
                "stereoflow-attention: shapes {:?} {:?} {:?} do not fit",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let out = if self.bf16 {
            crate::amx::attention_bf16(q, k, v, b * h, l, lk, d)
        } else {
            attention_f32(q, k, v, b * h, l, lk, d, dv)
        };
        Ok((CpuStorage::F32(out), Shape::from((b, h, l, dv))))
    }
}

/// The f32 attention over `heads` (batch x heads) of l queries and lk keys: per head and
/// block of query rows, S = q k^T into a buffer of the task's own, the softmax of each row,
/// then times v into the output rows. Scores never leave the task's buffer, where the candle
/// composition writes and rereads an (L x Lk) matrix per head. Over 16k keys the keys come
/// a chunk at a time with an online softmax (running max and sum per row, the output
/// rescaled as the max grows), so that the buffer stays within [`ATTENTION_TASK_FLOATS`].
#[allow(clippy::too_many_arguments)]
fn attention_f32(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    heads: usize,
    l: usize,
    lk: usize,
    d: usize,
    dv: usize,
) -> Vec<f32> {
    let fit = ATTENTION_TASK_FLOATS / (2 * lk).max(1);
    if fit >= 16 {
        let rows = fit.min(ATTENTION_MAX_ROWS).min(l.max(1));
        attention_f32_blocks(q, k, v, (heads, l, lk, d, dv), rows, lk)
    } else {
        let rows = ATTENTION_MAX_ROWS.min(l.max(1));
        let chunk = (ATTENTION_TASK_FLOATS / (2 * rows)).max(1);
        attention_f32_blocks(q, k, v, (heads, l, lk, d, dv), rows, chunk)
    }
}

/// [`attention_f32`] with `rows` query rows per task and keys taken `chunk` at a time (all
/// at once, the plain softmax, when `chunk >= lk`).
fn attention_f32_blocks(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    (heads, l, lk, d, dv): (usize, usize, usize, usize, usize),
    rows: usize,
    chunk: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; heads * l * dv];
    let chunk = chunk.clamp(1, lk.max(1));
    // Keys in several chunks: the online softmax, each output row normalised at the end.
    let online = chunk < lk;
    // One task per head and block of query rows.
    let tasks: Vec<(usize, usize, &mut [f32])> = out
        .chunks_mut(l * dv)
        .enumerate()
        .flat_map(|(head, oh)| {
            oh.chunks_mut(rows * dv)
                .enumerate()
                .map(move |(blk, dst)| (head, blk * rows, dst))
        })
        .collect();
    tasks
        .into_par_iter()
        .for_each_init(Vec::new, |scores: &mut Vec<f32>, (head, r0, dst)| {
            let n = dst.len() / dv;
            scores.resize(2 * n * chunk, 0.0);
            let (s, p) = scores.split_at_mut(n * chunk);
            let qh = &q[(head * l + r0) * d..];
            let (kh, vh) = (&k[head * lk * d..], &v[head * lk * dv..]);
            // Per row: the largest score so far and the sum of exp(score - that max).
            let mut maxes = vec![f32::NEG_INFINITY; n];
            let mut sums = vec![0f64; n];
            for c0 in (0..lk).step_by(chunk) {
                let c = chunk.min(lk - c0);
                let (s, p) = (&mut s[..n * c], &mut p[..n * c]);
                // SAFETY: s is n x c (row stride c); lhs the n x d query rows (row stride
                // d); rhs this chunk's k^T, d x c read from c x d keys (column stride d).
                unsafe {
                    matmul(
                        (n, c, d),
                        s.as_mut_ptr(),
                        c,
                        false,
                        MatRef::rows(qh.as_ptr(), d),
                        MatRef::cols(kh[c0 * d..].as_ptr(), d),
                        Parallelism::None,
                    );
                }
                if !online {
                    for (prow, srow) in p.chunks_exact_mut(lk).zip(s.chunks_exact(lk)) {
                        crate::fused::softmax_row(prow, srow);
                    }
                } else {
                    let rescale = c0 > 0;
                    for (i, (prow, srow)) in
                        p.chunks_exact_mut(c).zip(s.chunks_exact(c)).enumerate()
                    {
                        let max = crate::fused::row_max(srow).max(maxes[i]);
                        // A row of -inf scores so far contributes nothing (exp gives 0).
                        let shift = if max == f32::NEG_INFINITY { 0.0 } else { max };
                        if rescale && shift != maxes[i] {
                            let f = fastmath::exp(maxes[i] - shift);
                            sums[i] *= f as f64;
                            for o in &mut dst[i * dv..(i + 1) * dv] {
                                *o *= f;
                            }
                        }
                        maxes[i] = shift;
                        sums[i] += crate::fused::exp_shifted_sum(prow, srow, shift);
                    }
                }
                // SAFETY: dst is n x dv (row stride dv); lhs the n x c weights; rhs this
                // chunk's c x dv values (row stride dv). The first chunk writes dst, the
                // others add to it.
                unsafe {
                    matmul(
                        (n, dv, c),
                        dst.as_mut_ptr(),
                        dv,
                        c0 > 0,
                        MatRef::rows(p.as_ptr(), c),
                        MatRef::rows(vh[c0 * dv..].as_ptr(), dv),
                        Parallelism::None,
                    );
                }
            }
            if online {
                for (row, &sum) in dst.chunks_exact_mut(dv).zip(&sums) {
                    let inv = 1.0 / sum as f32;
                    for o in row {
                        *o *= inv;
                    }
                }
            }
        });
    out
}

/// Fewest rows of x one task of [`F32Linear`] multiplies.
const LINEAR_ROWS_PER_TASK: usize = 64;

/// The f32 linear layer, x (rows, in) wt (in, out) + bias, a block of rows per task, each
/// block's output started from the bias by the task itself. candle's matmul zeroes the
/// output and adds the broadcast bias on the calling thread: the StereoDiTs' and ViT's
/// linear layers spent a tenth of their time there with the other thread idle.
struct F32Linear;

impl CustomOp3 for F32Linear {
    fn name(&self) -> &'static str {
        "stereoflow-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, wt, bias] = f32_inputs("stereoflow-linear", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (inner, out) = l2.shape().dims2()?;
        let dims = l1.shape().dims();
        if dims.last() != Some(&inner) || bias.len() != out || inner == 0 || out == 0 {
            candle_core::bail!(
                "stereoflow-linear: weights {:?} do not fit input {:?}",
                (inner, out),
                l1.shape()
            );
        }
        let rows = x.len() / inner;
        let per_task = rows
            .div_ceil(TASKS_PER_THREAD * rayon::current_num_threads())
            .max(LINEAR_ROWS_PER_TASK);
        let y = crate::fastmath::par_filled(rows * out, per_task * out, |task, dst| {
            let n = dst.len() / out;
            for row in dst.chunks_exact_mut(out) {
                row.copy_from_slice(bias);
            }
            let xs = &x[task * per_task * inner..][..n * inner];
            // SAFETY: dst is n x out (row stride out), xs n x inner, wt inner x out, all
            // row-major and in bounds.
            unsafe {
                matmul(
                    (n, out, inner),
                    dst.as_mut_ptr(),
                    out,
                    true,
                    MatRef::rows(xs.as_ptr(), inner),
                    MatRef::rows(wt.as_ptr(), out),
                    Parallelism::None,
                );
            }
        });
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("dims checked non-empty") = out;
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }
}

/// The bf16 linear layer as a CustomOp2 of x and the bias, with the packed weights.
struct AmxLinear {
    weights: std::sync::Arc<crate::amx::PackedB>,
}

impl CustomOp2 for AmxLinear {
    fn name(&self) -> &'static str {
        "stereoflow-linear-bf16"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, bias] = f32_inputs("stereoflow-linear-bf16", [(s1, l1), (s2, l2)])?;
        let (inner, out) = self.weights.shape();
        let dims = l1.shape().dims();
        if dims.last() != Some(&inner) || bias.len() != out {
            candle_core::bail!(
                "stereoflow-linear-bf16: weights {:?} do not fit input {:?}",
                (inner, out),
                l1.shape()
            );
        }
        let rows = l1.shape().elem_count() / inner.max(1);
        let y = crate::amx::linear_bf16(x, &self.weights, bias, rows);
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("dims checked non-empty") = out;
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }
}

/// The bias as the ops' third input: (cout) f32, zeros if none.
fn bias_or_zeros(bias: Option<&Tensor>, cout: usize, like: &Tensor) -> Result<Tensor> {
    match bias {
        Some(b) => b.to_dtype(DType::F32)?.reshape(cout)?.contiguous(),
        None => Tensor::zeros(cout, DType::F32, like.device()),
    }
}

/// Output (N, O, H', W') of x (N, C, H, W) plus `bias`, as the conv ops' fallback returns it.
fn plus_bias(y: Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?),
        None => Ok(y),
    }
}

/// Fewest input and output channels a convolution needs to run on AMX in bf16 mode.
const AMX_MIN_CHANNELS: usize = 16;

/// Fewest output columns one task computes (all taps, all output channels).
const MIN_COLUMN_BLOCK: usize = 256;
/// Input floats (Cin x columns) a block aims at: its taps' reads stay in L2.
const BLOCK_FLOATS: usize = 96 * 1024;

/// Columns per task of a convolution over `len` columns reading `k_rows` input rows per
/// column: about BLOCK_FLOATS of input, at least MIN_COLUMN_BLOCK (on many threads the
/// rounding would otherwise make tiny GEMMs), at most a thread's share, in whole rounds.
fn column_block(len: usize, k_rows: usize) -> usize {
    let block = (BLOCK_FLOATS / k_rows.max(1))
        .clamp(
            MIN_COLUMN_BLOCK,
            len.div_ceil(rayon::current_num_threads())
                .max(MIN_COLUMN_BLOCK),
        )
        .min(len);
    whole_rounds(len, block, DIRECT_COLUMNS)
        .max(MIN_COLUMN_BLOCK)
        .min(len)
}
/// Below this many input channels the taps are gathered into one GEMM per block.
const GATHER_BELOW_CIN: usize = 16;
/// Below this many output channels a block accumulates its taps directly (`crate::direct`):
/// the GEMM's 64-row tiles would be mostly padding (the built-in model's 8-channel trunk ran
/// at 23 GFLOP/s through them).
const DIRECT_BELOW_COUT: usize = 32;
/// Largest input channels x taps the direct path takes: past it the GEMMs' reuse wins
/// (stereoflow-s's heads, 256 channels into 1-2, ran 1.5x slower direct), and its
/// cache-sized bands would be a row or two, their planes refilled for each. At 72 x 9 (the
/// stereoflow-cpu cost volume's 72 -> 8 over 24 slices) direct was 1.1-1.2x faster.
const DIRECT_MAX_INPUTS: usize = 648;
/// Columns the direct path's strips cover (column blocks come in multiples of it).
const DIRECT_COLUMNS: usize = 16;
/// Phase-plane floats a band of the direct path aims at (about L2's size).
const DIRECT_BAND_FLOATS: usize = 256 << 10;

struct TapGemmConv {
    padding: usize,
    stride: usize,
    /// (Cout, Cin, kh, kw) of the weights, the second input (the bias is the third).
    weight_shape: (usize, usize, usize, usize),
    /// bf16 on AMX (amx::conv2d_bf16) instead of the f32 GEMMs.
    bf16: bool,
    /// The weights in AMX's layout, when the layer keeps them (else made per call).
    prepared: Option<std::sync::Arc<crate::amx::ConvWeights>>,
    /// The f32 weights in the path's layout, when the layer keeps them (else made per call).
    f32_weights: Option<F32Weights>,
    /// ReLU on the output.
    relu: bool,
}

impl CustomOp3 for TapGemmConv {
    fn name(&self) -> &'static str {
        "stereoflow-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, weights, bias] = f32_inputs("stereoflow-conv2d", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (n, cin, h, wd) = l1.shape().dims4()?;
        let (cout, cin_w, kh, kw) = self.weight_shape;
        if cin_w != cin || weights.len() != cout * cin * kh * kw || bias.len() != cout {
            candle_core::bail!(
                "stereoflow-conv2d: weights {:?} do not fit {cin} input channels",
                self.weight_shape
            );
        }
        let (s, p) = (self.stride, self.padding);
        if self.bf16 {
            if h + 2 * p < kh || wd + 2 * p < kw {
                candle_core::bail!(
                    "stereoflow-conv2d: kernel {kh}x{kw} larger than the padded input"
                );
            }
            let made;
            let prepared = match &self.prepared {
                Some(w) if w.shape() == self.weight_shape => w.as_ref(),
                _ => {
                    made = crate::amx::ConvWeights::new(weights, self.weight_shape);
                    &made
                }
            };
            let out = crate::amx::conv2d_bf16(x, prepared, bias, (n, cin, h, wd), p, s, self.relu);
            let (hout, wout) = ((h + 2 * p - kh) / s + 1, (wd + 2 * p - kw) / s + 1);
            return Ok((CpuStorage::F32(out), Shape::from((n, cout, hout, wout))));
        }
        if (kh, kw, s, p) == (1, 1, 1, 0) {
            return Ok(conv1x1(
                x,
                weights,
                bias,
                n,
                cin,
                cout,
                h * wd,
                Shape::from((n, cout, h, wd)),
                self.relu,
            ));
        }
        if (kh, kw, p) == (1, 1, 0) && h > 0 && wd > 0 {
            // Strided 1x1 (the residual shortcuts): the pixels it reads gathered, then one
            // GEMM. Through the phase planes it copied all s x s phases of the input for one.
            let (hout, wout) = ((h - 1) / s + 1, (wd - 1) / s + 1);
            let sub = fastmath::par_filled(n * cin * hout * wout, hout * wout, |plane, dst| {
                let src = &x[plane * h * wd..(plane + 1) * h * wd];
                for (oy, row) in dst.chunks_exact_mut(wout).enumerate() {
                    for (d, &v) in row
                        .iter_mut()
                        .zip(src[oy * s * wd..(oy * s + 1) * wd].iter().step_by(s))
                    {
                        *d = v;
                    }
                }
            });
            return Ok(conv1x1(
                &sub,
                weights,
                bias,
                n,
                cin,
                cout,
                hout * wout,
                Shape::from((n, cout, hout, wout)),
                self.relu,
            ));
        }
        let (hp, wp) = (h + 2 * p, wd + 2 * p);
        if hp < kh || wp < kw {
            candle_core::bail!(
                "stereoflow-conv2d: kernel {kh}x{kw} larger than the padded input {hp}x{wp}"
            );
        }
        let path = conv_path(cout, cin, (kh, kw), s);
        let prepared = F32Weights::values_for(&self.f32_weights, path, self.weight_shape);
        let out = conv_taps_io(
            Io::Fresh(x),
            path,
            weights,
            prepared,
            bias,
            (n, cin, h, wd),
            (cout, kh, kw),
            p,
            s,
            self.relu,
            BAND_FLOATS,
        );
        let (hout, wout) = ((hp - kh) / s + 1, (wp - kw) / s + 1);
        Ok((CpuStorage::F32(out), Shape::from((n, cout, hout, wout))))
    }
}

/// Phase-plane floats a band of output rows aims at: large maps are convolved a band
/// at a time, so the planes (a padded copy of the input) never hold the whole image.
/// 4 MB: with 16 MB bands the planes and the in-place band buffers were fresh pages on
/// every call (stereoflow-s 512x256: 500K page faults, 385K now); 1 MB bands were slower.
const BAND_FLOATS: usize = 1 << 20;

/// conv2d in f32 into a new buffer: [`conv_taps_io`] with [`Io::Fresh`], weights as stored.
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
fn conv_taps(
    x: &[f32],
    raw_weights: &[f32],
    bias: &[f32],
    dims: (usize, usize, usize, usize),
    kernel: (usize, usize, usize),
    p: usize,
    s: usize,
    relu: bool,
    band_floats: usize,
) -> Vec<f32> {
    let path = conv_path(kernel.0, dims.1, (kernel.1, kernel.2), s);
    conv_taps_io(
        Io::Fresh(x),
        path,
        raw_weights,
        None,
        bias,
        dims,
        kernel,
        p,
        s,
        relu,
        band_floats,
    )
}

/// conv2d in f32 by tap GEMMs (the module's notes), or by direct accumulation for few
/// output channels (`crate::direct`; at stride 1 without planes), a band of output rows at a time:
/// each band's phase planes are filled from the input (with the rows its taps reach
/// beyond it), and each column block of the band accumulates its taps in a buffer of
/// its own, then writes its valid columns (bias added, ReLU when `relu`) to the output.
/// Nothing image-sized is held besides the output (none at all [`Io::InPlace`], which
/// needs stride 1, cout == cin and padding (k - 1) / 2). Bands hold about `band_floats`
/// floats of planes (at least one output row). Returns the new buffer (empty in place).
#[allow(clippy::too_many_arguments)]
fn conv_taps_io(
    io: Io,
    path: ConvPath,
    raw_weights: &[f32],
    prepared: Option<&[f32]>,
    bias: &[f32],
    (n, cin, h, wd): (usize, usize, usize, usize),
    (cout, kh, kw): (usize, usize, usize),
    p: usize,
    s: usize,
    relu: bool,
    band_floats: usize,
) -> Vec<f32> {
    let (hp, wp) = (h + 2 * p, wd + 2 * p);
    let (hout, wout) = ((hp - kh) / s + 1, (wp - kw) / s + 1);
    let wq = wp.div_ceil(s);
    // Plane rows a band of r output rows reads: r, the taps' reach below it, and one extra
    // row that keeps every tap's shifted view of r * wq columns inside its plane.
    let reach = (kh - 1) / s;
    assert!(
        path != ConvPath::Winograd || (kh, kw, s) == (3, 3, 1),
        "conv: Winograd needs a 3x3 stride-1 kernel"
    );
    let (direct, gather, winograd) = (
        path == ConvPath::Direct,
        path == ConvPath::Gathered,
        path == ConvPath::Winograd,
    );
    // The direct path reads each plane value once per strip: its bands stay cache-sized.
    let band_floats = if direct {
        band_floats.min(DIRECT_BAND_FLOATS)
    } else {
        band_floats
    };
    if direct && s == 1 && crate::direct::covers(kw) {
        // Stride 1 reads the unpadded input itself: no planes, no crop, no band copies.
        return crate::direct::conv(
            io,
            raw_weights,
            bias,
            (n, cin, h, wd),
            (cout, kh, kw),
            p,
            relu,
            band_floats,
        );
    }
    let in_place = matches!(io, Io::InPlace(_));
    // In place, a band is written once the next band's planes are filled: the bands after
    // that read from p rows above their first, so a band must be at least p rows.
    let min_rows = if in_place { p.max(1) } else { 1 };
    let band_rows = (band_floats / (s * s * cin * wq).max(1))
        .saturating_sub(reach + 1)
        .max(min_rows)
        .clamp(1, hout.max(1));
    // Winograd's tiles are four rows: bands of whole tiles (a band cut mid-tile would
    // compute part of a tile more per band, and its outputs would round unlike the whole
    // image's), each reading its tiles' whole patches.
    let tile = crate::winograd::TILE;
    let band_rows = if winograd && band_rows < hout {
        (band_rows / tile * tile).max(tile).min(hout)
    } else {
        band_rows
    };
    let hq = if winograd {
        crate::winograd::plane_rows(band_rows)
    } else {
        band_rows + reach + 1
    };
    let plane = hq * wq;
    // The per-tap GEMMs read the weights tap-major, Winograd transformed (the gathered path
    // reads them as stored, the direct path its own packing): the layer's copy, or one made
    // for this call.
    let taps = kh * kw;
    let made;
    let weights: &[f32] = match prepared {
        _ if gather || direct => &[],
        Some(t) => t,
        None if winograd => {
            made = WinogradWeights::new(raw_weights, (cout, cin, kh, kw)).into_values();
            &made
        }
        None => {
            made = TapMajor::new(raw_weights, (cout, cin, kh, kw)).values;
            &made
        }
    };
    let packed_direct = if direct {
        crate::direct::pack(raw_weights, cout, cin * taps)
    } else {
        Vec::new()
    };
    let out_len = n * cout * hout * wout;
    let (x_at, mut out, mut band_bufs) = match io {
        Io::Fresh(x) => {
            debug_assert_eq!(x.len(), n * cin * h * wd);
            // Not zeroed: the bands write every output value (set_len below).
            (x.as_ptr(), Vec::<f32>::with_capacity(out_len), Vec::new())
        }
        Io::InPlace(x) => {
            assert!(
                s == 1 && cout == cin && (hout, wout) == (h, wd) && x.len() == n * cin * h * wd,
                "conv in place: the output must have the input's shape"
            );
            (
                x.as_mut_ptr() as *const f32,
                Vec::new(),
                (0..2)
                    .map(|_| fastmath::par_filled(cout * band_rows * wout, 1 << 16, |_, _| {}))
                    .collect(),
            )
        }
    };
    // Zeroed by all threads (the padding stays zero): on the calling thread alone, its
    // zeroing and page faults kept the others waiting.
    let mut planes = crate::fastmath::par_filled(s * s * cin * plane, 1 << 16, |_, _| {});
    // Rows of input a block reads per GEMM: cin, or all taps' cin x kh x kw when gathered.
    let k_rows = if gather { cin * kh * kw } else { cin };
    // Writes a finished band buffer (cout x band_rows x wout, `rows` valid) over rows r0.. of
    // image b (in place only).
    let flush = |band: &[f32], b: usize, r0: usize, rows: usize| {
        let at = SendPtr(x_at as *mut f32);
        band.par_chunks(band_rows * wout)
            .enumerate()
            .for_each(|(o, src)| {
                // SAFETY: rows r0..r0+rows of channel o of image b lie inside the input buffer; no
                // band's planes will read them again (see the band loop), and no slice of the
                // input is alive while this runs.
                unsafe {
                    std::ptr::copy_nonoverlapping(
                        src.as_ptr(),
                        at.get().add(((b * cout + o) * h + r0) * wd),
                        rows * wout,
                    )
                };
            });
    };
    for b in 0..n {
        let mut pending: Option<(usize, usize, usize)> = None; // (band buffer, r0, rows) not yet written
        for (k, r0) in (0..hout).step_by(band_rows).enumerate() {
            let rows = band_rows.min(hout - r0);
            {
                // SAFETY: image b of the input, no other reference to it alive. In place, the
                // rows this band reads (from r0 - p on) are still the input's: the bands
                // written so far end at r0 - band_rows <= r0 - p.
                let xb =
                    unsafe { std::slice::from_raw_parts(x_at.add(b * cin * h * wd), cin * h * wd) };
                fill_planes(&mut planes, xb, cin, h, wd, p, s, r0, hq, wq);
            }
            if let Some((i, r, n_rows)) = pending.take() {
                flush(&band_bufs[i], b, r, n_rows);
            }
            // Fresh: the output image, rows r0..; in place: band buffer k % 2, rows 0..
            let (dst_at, dst_rows, row_off) = if in_place {
                pending = Some((k % 2, r0, rows));
                (SendPtr(band_bufs[k % 2].as_mut_ptr()), band_rows, 0)
            } else {
                (
                    SendPtr(unsafe { out.as_mut_ptr().add(b * cout * hout * wout) }),
                    hout,
                    r0,
                )
            };
            if winograd {
                let band = crate::winograd::Band {
                    cin,
                    hq,
                    wq,
                    rows,
                    wout,
                    dst: dst_at,
                    dst_rows,
                    row_off,
                };
                crate::winograd::band(&planes, &band, weights, bias, relu);
                continue;
            }
            let wide = rows * wq;
            // Column blocks in parallel, each running every tap on its block with a
            // single-threaded GEMM: the block's input stays in cache across the taps, and the
            // threads never wait on each other inside a GEMM.
            let block = column_block(wide, k_rows);
            // Small maps have few column blocks: output channels are split too (in multiples of
            // the GEMM's 64-row tiles), so every thread has work; each split reads the same
            // block of planes. The gathered and direct paths keep whole blocks (the im2col is
            // per task; the direct loop covers every output channel itself).
            let col_blocks = wide.div_ceil(block);
            let m_rows = if gather || direct {
                cout
            } else {
                output_channel_part(cout, col_blocks)
            };
            let m_splits = cout.div_ceil(m_rows);
            let planes = &planes;
            (0..col_blocks * m_splits).into_par_iter().for_each_init(
                Vec::new,
                |buffers: &mut Vec<f32>, task| {
                    let (blk, m0) = (task / m_splits, (task % m_splits) * m_rows);
                    let rows_m = m_rows.min(cout - m0);
                    let c0 = blk * block;
                    let cols = block.min(wide - c0);
                    let tap_offset = |ky: usize, kx: usize| {
                        ((ky % s) * s + kx % s) * cin * plane + (ky / s) * wq + kx / s + c0
                    };
                    let im2col_len = if gather { k_rows * cols } else { 0 };
                    buffers.resize(rows_m * cols + im2col_len, 0.0);
                    let (dst, im2col) = buffers.split_at_mut(rows_m * cols);
                    for (row, &bv) in dst.chunks_exact_mut(cols).zip(&bias[m0..]) {
                        row.fill(bv);
                    }
                    // One GEMM into dst: a rows_m x k lhs (row-major) times a k x cols rhs (row stride rhs_rs).
                    let mut run = |lhs: *const f32, rhs: *const f32, rhs_rs: usize, k: usize| {
                        // SAFETY: dst is this task's rows_m x cols buffer; lhs a row-major rows_m x k
                        // matrix inside the weights (output channels m0..); rhs a k x cols matrix
                        // with row stride rhs_rs inside the planes or im2col (the extra plane row
                        // keeps every tap's view inside its plane).
                        unsafe {
                            matmul(
                                (rows_m, cols, k),
                                dst.as_mut_ptr(),
                                cols,
                                true,
                                MatRef::rows(lhs, k),
                                MatRef::rows(rhs, rhs_rs),
                                Parallelism::None,
                            );
                        }
                    };
                    if direct {
                        let offsets: Vec<usize> = (0..cin)
                            .flat_map(|c| {
                                (0..taps).map(move |t| tap_offset(t / kw, t % kw) + c * plane)
                            })
                            .collect();
                        crate::direct::taps_over_planes(
                            dst,
                            cols,
                            &packed_direct,
                            planes,
                            &offsets,
                        );
                    } else if gather {
                        // Few input channels: one GEMM with K = cin x taps over this block's gathered
                        // columns, instead of taps GEMMs with a tiny K each.
                        for c in 0..cin {
                            for ky in 0..kh {
                                for kx in 0..kw {
                                    let src = tap_offset(ky, kx) + c * plane;
                                    let row = (c * kh + ky) * kw + kx;
                                    im2col[row * cols..(row + 1) * cols]
                                        .copy_from_slice(&planes[src..src + cols]);
                                }
                            }
                        }
                        run(
                            raw_weights[m0 * k_rows..].as_ptr(),
                            im2col.as_ptr(),
                            cols,
                            k_rows,
                        );
                    } else {
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let lhs = weights[((ky * kw + kx) * cout + m0) * cin..].as_ptr();
                                run(lhs, planes[tap_offset(ky, kx)..].as_ptr(), plane, cin);
                            }
                        }
                    }
                    if relu {
                        for v in dst.iter_mut() {
                            *v = v.max(0.0);
                        }
                    }
                    // Column q of the band's wide map is output (r0 + q / wq, q % wq): keep q % wq < wout.
                    for (o, src) in dst
                        .chunks_exact(cols)
                        .enumerate()
                        .map(|(i, src)| (m0 + i, src))
                    {
                        for (q, row, col, len) in output_runs(c0, c0 + cols, wq, wout) {
                            let at = (o * dst_rows + row_off + row) * wout + col;
                            // SAFETY: output row r0 + row of channel o, columns col..col+len,
                            // inside the output image or the band buffer: only this block
                            // maps to them (its columns q are its own). Raw writes: the fresh
                            // output is not initialised yet.
                            unsafe {
                                std::ptr::copy_nonoverlapping(
                                    src[q - c0..q - c0 + len].as_ptr(),
                                    dst_at.get().add(at),
                                    len,
                                )
                            };
                        }
                    }
                },
            );
        }
        if let Some((i, r, n_rows)) = pending.take() {
            flush(&band_bufs[i], b, r, n_rows);
        }
    }
    if !in_place {
        // SAFETY: every output value was written: the bands cover rows 0..hout of each
        // image, a band's column blocks cover its rows * wq wide columns, and output_runs
        // maps them onto every (row, col < wout).
        unsafe { out.set_len(out_len) };
    }
    out
}

/// A 1x1 convolution is one GEMM per image straight from the input into the
/// output: no planes, no crop; ReLU per block while it is in cache.
#[allow(clippy::too_many_arguments)]
fn conv1x1(
    x: &[f32],
    weights: &[f32],
    bias: &[f32],
    n: usize,
    cin: usize,
    cout: usize,
    pixels: usize,
    shape: Shape,
    relu: bool,
) -> (CpuStorage, Shape) {
    // Not zeroed on this thread: every value is first written with its bias by the task
    // that owns its columns (set_len below).
    let out_len = n * cout * pixels;
    let mut out: Vec<f32> = Vec::with_capacity(out_len);
    let block = column_block(pixels, cin);
    for b in 0..n {
        let xb = &x[b * cin * pixels..(b + 1) * cin * pixels];
        // SAFETY: image b's cout x pixels values lie inside the allocation.
        let dst_at = SendPtr(unsafe { out.as_mut_ptr().add(b * cout * pixels) });
        (0..pixels.div_ceil(block)).into_par_iter().for_each(|blk| {
            let c0 = blk * block;
            let cols = block.min(pixels - c0);
            // The bias first, by this block while its columns are about to be used.
            for (o, &bv) in bias.iter().enumerate() {
                for i in 0..cols {
                    // SAFETY: row o's column c0 + i of this image, written only by this task
                    // (raw writes: the values are not initialised yet).
                    unsafe { dst_at.get().add(o * pixels + c0 + i).write(bv) };
                }
            }
            // SAFETY: this task writes only columns c0..c0+cols of the image's output (cout x
            // pixels); lhs is the cout x cin weights, rhs columns c0.. of the cin x pixels input.
            unsafe {
                matmul(
                    (cout, cols, cin),
                    dst_at.get().add(c0),
                    pixels,
                    true,
                    MatRef::rows(weights.as_ptr(), cin),
                    MatRef::rows(xb.as_ptr().add(c0), pixels),
                    Parallelism::None,
                );
            }
            if relu {
                for o in 0..cout {
                    // SAFETY: row o's columns c0..c0+cols of this image, written only by this task.
                    let row = unsafe {
                        std::slice::from_raw_parts_mut(dst_at.get().add(o * pixels + c0), cols)
                    };
                    for v in row {
                        *v = v.max(0.0);
                    }
                }
            }
        });
    }
    // SAFETY: every image's blocks wrote their columns of every output row (the bias).
    unsafe { out.set_len(out_len) };
    (CpuStorage::F32(out), shape)
}

/// Copies the rows of one image (cin, h, w) that a band of output rows from `r0` reads
/// into the s x s zero-padded phase planes (each cin x hq x wq): padded pixel (y, x)
/// goes to plane (y % s, x % s) at (y / s - r0, x / s). Plane rows outside the image are
/// zeroed; the padding columns are never written, so `planes` must start zeroed.
#[allow(clippy::too_many_arguments)]
fn fill_planes(
    planes: &mut [f32],
    x: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    p: usize,
    s: usize,
    r0: usize,
    hq: usize,
    wq: usize,
) {
    let plane = hq * wq;
    // Phase (py, px) of channel c is planes[((py * s + px) * cin + c) * plane ..]: split by phase
    // and channel so channels fill in parallel.
    planes
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(i, dst)| {
            let (phase, c) = (i / cin, i % cin);
            let (py, px) = (phase / s, phase % s);
            // Input columns ix with (ix + p) % s == px land at column (ix + p) / s.
            let first = (px + s - p % s) % s;
            let col = (first + p) / s;
            let image = &x[c * h * w..(c + 1) * h * w];
            for (rr, out) in dst.chunks_exact_mut(wq).enumerate() {
                let y = (r0 + rr) * s + py;
                let Some(iy) = y.checked_sub(p).filter(|&iy| iy < h && first < w) else {
                    out.fill(0.0);
                    continue;
                };
                let row = &image[iy * w..(iy + 1) * w];
                if s == 1 {
                    out[col..col + w].copy_from_slice(row);
                } else {
                    for (d, &v) in out[col..].iter_mut().zip(row[first..].iter().step_by(s)) {
                        *d = v;
                    }
                }
            }
        });
}

/// Transposed conv2d of x (N, Cin, H, W) with w (Cin, Cout, kh, kw), square
/// padding and stride, no output padding, dilation 1, one group; `bias` (Cout) added.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    let fast =
        x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32 && stride > 0;
    if !fast {
        return plus_bias(x.conv_transpose2d(w, padding, 0, stride, 1)?, bias);
    }
    let bias = bias_or_zeros(bias, w.dim(1)?, w)?;
    x.contiguous()?.apply_op3_no_bwd(
        &w.contiguous()?,
        &bias,
        &GemmCol2im {
            padding,
            stride,
            weight_shape: w.dims4()?,
        },
    )
}

struct GemmCol2im {
    padding: usize,
    stride: usize,
    /// (Cin, Cout, kh, kw) of the weights, the second input (the bias is the third).
    weight_shape: (usize, usize, usize, usize),
}

impl CustomOp3 for GemmCol2im {
    fn name(&self) -> &'static str {
        "stereoflow-conv-transpose2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, weights, bias] = f32_inputs(
            "stereoflow-conv-transpose2d",
            [(s1, l1), (s2, l2), (s3, l3)],
        )?;
        let (n, cin, h, wd) = l1.shape().dims4()?;
        let (cin_w, cout, kh, kw) = self.weight_shape;
        if cin_w != cin || weights.len() != cin * cout * kh * kw || bias.len() != cout {
            candle_core::bail!(
                "stereoflow-conv-transpose2d: weights {:?} do not fit {cin} input channels",
                self.weight_shape
            );
        }
        let (s, p) = (self.stride, self.padding);
        let (hfull, wfull) = ((h - 1) * s + kh, (wd - 1) * s + kw);
        if hfull <= 2 * p || wfull <= 2 * p {
            candle_core::bail!("stereoflow-conv-transpose2d: padding {p} leaves no output");
        }
        let (hout, wout) = (hfull - 2 * p, wfull - 2 * p);
        let rows = cout * kh * kw;
        let pixels = h * wd;
        let mut cols = vec![0f32; rows * pixels];
        let mut out = vec![0f32; n * cout * hout * wout];
        let threads = rayon::current_num_threads();
        for b in 0..n {
            let xb = &x[b * cin * pixels..(b + 1) * cin * pixels];
            let par = if rows * pixels * cin > 1 << 18 && threads > 1 {
                Parallelism::Rayon(threads)
            } else {
                Parallelism::None
            };
            // SAFETY: cols is rows x pixels (row stride pixels); lhs element (r, c) is
            // weights[c * rows + r] (the transpose of the (Cin, Cout*kh*kw) weights); rhs is
            // the image, cin x pixels.
            unsafe {
                matmul(
                    (rows, pixels, cin),
                    cols.as_mut_ptr(),
                    pixels,
                    false,
                    MatRef::cols(weights.as_ptr(), rows),
                    MatRef::rows(xb.as_ptr(), pixels),
                    par,
                );
            }
            let ob = &mut out[b * cout * hout * wout..(b + 1) * cout * hout * wout];
            ob.par_chunks_mut(hout * wout)
                .enumerate()
                .for_each(|(o, plane)| {
                    plane.fill(bias[o]);
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let col = &cols[((o * kh + ky) * kw + kx) * pixels..][..pixels];
                            for iy in 0..h {
                                let oy = (iy * s + ky) as isize - p as isize;
                                if oy < 0 || oy as usize >= hout {
                                    continue;
                                }
                                let dst = &mut plane[oy as usize * wout..(oy as usize + 1) * wout];
                                for (ix, &v) in col[iy * wd..(iy + 1) * wd].iter().enumerate() {
                                    let ox = (ix * s + kx) as isize - p as isize;
                                    if ox >= 0 && (ox as usize) < wout {
                                        dst[ox as usize] += v;
                                    }
                                }
                            }
                        }
                    }
                });
        }
        Ok((CpuStorage::F32(out), Shape::from((n, cout, hout, wout))))
    }
}

/// The two taps of 1D linear sampling at `pos` over a signal of last + 1 values, as every
/// lookup here samples: floor(pos) and floor(pos) + 1 with weights 1 - a and a, a tap
/// outside [0, last] reading zero (NaN positions give NaN).
#[derive(Clone, Copy)]
struct LinearTaps {
    i0: usize,
    i1: usize,
    in0: bool,
    in1: bool,
    a: f32,
}

impl LinearTaps {
    #[inline(always)]
    fn at(pos: f32, last: f32) -> Self {
        let f = pos.floor();
        let (in0, in1) = (f >= 0.0 && f <= last, f + 1.0 >= 0.0 && f + 1.0 <= last);
        Self {
            i0: f.clamp(0.0, last) as usize,
            i1: (f + 1.0).clamp(0.0, last) as usize,
            in0,
            in1,
            a: pos - f,
        }
    }

    /// The sampled value, `read(t)` giving the signal at tap t (only for taps inside).
    #[inline(always)]
    fn mix(self, read: impl Fn(usize) -> f32) -> f32 {
        let t0 = if self.in0 { read(self.i0) } else { 0.0 };
        let t1 = if self.in1 { read(self.i1) } else { 0.0 };
        t0 * (1.0 - self.a) + t1 * self.a
    }
}
/// Correlation lookup: `left` (M, C), already scaled by 1/sqrt(C), holds one row per
/// pixel of `rows` image rows of `width` pixels each (M = rows * width); `right` (rows, L, C)
/// the right features of those rows at this pyramid level; `x` (M, K) positions in level
/// units. Returns (M, K): linear interpolation of dot(left, right[row, t]) between the taps
/// t = floor(x) and floor(x) + 1, zero outside [0, L-1], as sample1d on the stored volume.
pub fn corr_sample(left: &Tensor, right: &Tensor, x: &Tensor, width: usize) -> Result<Tensor> {
    left.contiguous()?.apply_op3_no_bwd(
        &right.contiguous()?,
        &x.contiguous()?,
        &CorrSample { width },
    )
}

struct CorrSample {
    width: usize,
}

impl CustomOp3 for CorrSample {
    fn name(&self) -> &'static str {
        "stereoflow-corr-sample"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [fl, fr, xs] = f32_inputs("stereoflow-corr-sample", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (m, c) = l1.shape().dims2()?;
        let (rows, l, c2) = l2.shape().dims3()?;
        let (mx, k) = l3.shape().dims2()?;
        if c2 != c || mx != m || rows * self.width != m || l == 0 {
            candle_core::bail!(
                "stereoflow-corr-sample: shapes {:?} {:?} {:?} do not fit width {}",
                l1.shape(),
                l2.shape(),
                l3.shape(),
                self.width
            );
        }
        let last = (l - 1) as f32;
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(p, q)| p * q).sum::<f32>();
        let mut out = vec![0f32; m * k];
        const ROWS: usize = 64;
        out.par_chunks_mut(k.max(1) * ROWS)
            .enumerate()
            .for_each(|(group, dsts)| {
                for (r, dst) in dsts.chunks_mut(k.max(1)).enumerate() {
                    let px = group * ROWS + r;
                    let feat = &fl[px * c..(px + 1) * c];
                    let row = &fr[(px / self.width) * l * c..(px / self.width + 1) * l * c];
                    for (j, &xj) in xs[px * k..(px + 1) * k].iter().enumerate() {
                        dst[j] =
                            LinearTaps::at(xj, last).mix(|t| dot(feat, &row[t * c..(t + 1) * c]));
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((m, k))))
    }
}

/// The lookup of one pyramid level written straight into its channels of `out` (B, CH, H, W)
/// on the CPU: for pixel (b, y, x) with disparity d = disp (B, 1, H, W), the C signals of
/// v (B*H*W, C, L) at that pixel sampled as [`sample1d`] at p / scale + k for k = -radius
/// ..= radius, p = x - d when `from_x` (the correlation) else d (the GEV), go to channels
/// channel + c * K + (k + radius), K = 2 radius + 1. The same values as the composition
/// (positions, sample1d, concatenation, permute), without its temporaries.
#[allow(clippy::too_many_arguments)]
pub fn sample_into(
    out: &Tensor,
    v: &Tensor,
    disp: &Tensor,
    channel: usize,
    scale: f32,
    radius: usize,
    from_x: bool,
) -> Result<()> {
    let op = SampleInto {
        channel,
        inv_scale: 1.0 / scale,
        radius,
        from_x,
    };
    out.inplace_op3(&v.contiguous()?, &disp.contiguous()?, &op)
}

struct SampleInto {
    channel: usize,
    inv_scale: f32,
    radius: usize,
    from_x: bool,
}

/// How many pixels ahead [`SampleInto`] asks for the signals it will read. Each pixel's
/// signals lie in a row of their own (768 bytes apart for stereoflow-cpu's 1/4-scale
/// correlation), of which the taps read one or two cache lines: from DRAM at most pixels
/// (the volume is 19 MB at Motorcycle), one miss after another without the hint.
const LOOKUP_PREFETCH: usize = 8;

impl SampleInto {
    /// The position of tap 0 for the pixel at column x with disparity d, in the
    /// composition's order: (x - d) * (1 / scale), then the offset.
    #[inline(always)]
    fn base(&self, x: usize, d: f32) -> f32 {
        if self.from_x {
            (x as f32 - d) * self.inv_scale
        } else {
            d * self.inv_scale
        }
    }

    /// Hints the cache lines of pixel px's taps (disparity d, column x) into L1.
    #[inline(always)]
    fn prefetch(&self, v: &[f32], d: f32, x: usize, px: usize, c: usize, l: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            let base = self.base(x, d);
            let first = (base - self.radius as f32)
                .floor()
                .clamp(0.0, (l - 1) as f32) as usize;
            let last = (base + self.radius as f32 + 1.0)
                .floor()
                .clamp(0.0, (l - 1) as f32) as usize;
            for cc in 0..c {
                let row = (px * c + cc) * l;
                for t in [first, last] {
                    // SAFETY: a prefetch reads nothing (and the address is inside v: t < l).
                    unsafe {
                        std::arch::x86_64::_mm_prefetch(
                            v.as_ptr().wrapping_add(row + t) as *const i8,
                            std::arch::x86_64::_MM_HINT_T0,
                        )
                    };
                }
            }
        }
    }
}

impl candle_core::InplaceOp3 for SampleInto {
    fn name(&self) -> &'static str {
        "stereoflow-sample-into"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let [v, disp] = f32_inputs("stereoflow-sample-into", [(s2, l2), (s3, l3)])?;
        let (b, ch, h, w) = l1.shape().dims4()?;
        let (m, c, l) = l2.shape().dims3()?;
        let k = 2 * self.radius + 1;
        if l3.shape().dims4()? != (b, 1, h, w)
            || m != b * h * w
            || l == 0
            || self.channel + c * k > ch
        {
            candle_core::bail!(
                "stereoflow-sample-into: {:?} into channel {} of {:?} at disparity {:?}",
                l2.shape(),
                self.channel,
                l1.shape(),
                l3.shape()
            );
        }
        let out = f32_input_mut("stereoflow-sample-into", s1, l1)?;
        let last = (l - 1) as f32;
        let plane = h * w;
        let at = SendPtr(out.as_mut_ptr());
        // One task per image row; it writes row y of its channels only.
        // The row loop runs compiled for AVX-512 / AVX2 (floor and the clamps inline there;
        // the baseline build calls floorf per tap).
        (0..b * h).into_par_iter().for_each(|row| {
            fastmath::vectorized(
                #[inline(always)]
                || {
                    let (bi, y) = (row / h, row % h);
                    for x in 0..w {
                        let px = row * w + x;
                        if x + LOOKUP_PREFETCH < w {
                            self.prefetch(
                                v,
                                disp[px + LOOKUP_PREFETCH],
                                x + LOOKUP_PREFETCH,
                                px + LOOKUP_PREFETCH,
                                c,
                                l,
                            );
                        }
                        let base = self.base(x, disp[px]);
                        let signals = &v[px * c * l..(px + 1) * c * l];
                        for j in 0..k {
                            let taps = LinearTaps::at(base + (j as f32 - self.radius as f32), last);
                            for cc in 0..c {
                                let sig = &signals[cc * l..(cc + 1) * l];
                                let o = (bi * ch + self.channel + cc * k + j) * plane + y * w + x;
                                // SAFETY: o < b * ch * plane (checked shapes); only this task writes
                                // row y of image bi.
                                unsafe { *at.get().add(o) = taps.mix(|t| sig[t]) };
                            }
                        }
                    }
                },
            )
        });
        Ok(())
    }
}

/// 1D linear sampling of v (M, C, L) at x (M, K) -> (M, C, K), exactly as
/// [`sample1d_composed`] (taps floor(x) and floor(x) + 1, weights 1 - a and a,
/// taps outside [0, L-1] read zero; NaN positions give NaN).
pub fn sample1d(v: &Tensor, x: &Tensor) -> Result<Tensor> {
    if !(v.device().is_cpu() && v.dtype() == DType::F32 && x.dtype() == DType::F32) {
        return sample1d_composed(v, x);
    }
    v.contiguous()?
        .apply_op2_no_bwd(&x.contiguous()?, &Sample1d)
}

/// [`sample1d`] as candle ops (the path off the CPU, and the kernel's test): 1D linear
/// sampling of v (M, C, L) at x (M, K) in index units -> (M, C, K).
/// Taps floor(x) and floor(x)+1 with weights (1-a, a); taps outside [0, L-1] read zero
/// (grid_sample, align_corners=True, zero padding, along x only).
pub fn sample1d_composed(v: &Tensor, x: &Tensor) -> Result<Tensor> {
    let (m, c, l) = v.dims3()?;
    let k = x.dim(1)?;
    let x0 = x.floor()?;
    let a = (x - &x0)?.unsqueeze(1)?;
    let x1 = (&x0 + 1.0)?;
    let last = (l - 1) as f64;
    let tap = |xi: &Tensor| -> Result<Tensor> {
        let inside = xi
            .ge(0.0)?
            .mul(&xi.le(last)?)?
            .to_dtype(v.dtype())?
            .unsqueeze(1)?;
        let idx = xi.clamp(0.0, last)?.to_dtype(DType::U32)?.unsqueeze(1)?;
        let idx = idx.expand((m, c, k))?.contiguous()?;
        v.contiguous()?.gather(&idx, 2)?.broadcast_mul(&inside)
    };
    let v0 = tap(&x0)?;
    let v1 = tap(&x1)?;
    let w0 = a.affine(-1.0, 1.0)?;
    v0.broadcast_mul(&w0)?.add(&v1.broadcast_mul(&a)?)
}

struct Sample1d;

impl CustomOp2 for Sample1d {
    fn name(&self) -> &'static str {
        "stereoflow-sample1d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [v, x] = f32_inputs("stereoflow-sample1d", [(s1, l1), (s2, l2)])?;
        let (m, c, l) = l1.shape().dims3()?;
        let (mx, k) = l2.shape().dims2()?;
        if mx != m || l == 0 {
            candle_core::bail!(
                "stereoflow-sample1d: {m} signals of length {l} but {mx} rows of positions"
            );
        }
        let last = (l - 1) as f32;
        let mut out = vec![0f32; m * c * k];
        // Rows in groups, so that a task is worth its scheduling.
        const ROWS: usize = 256;
        let row_len = (c * k).max(1);
        out.par_chunks_mut(row_len * ROWS)
            .enumerate()
            .for_each(|(group, dsts)| {
                for (r, dst) in dsts.chunks_mut(row_len).enumerate() {
                    let row = group * ROWS + r;
                    let signals = &v[row * c * l..(row + 1) * c * l];
                    for (j, &xj) in x[row * k..(row + 1) * k].iter().enumerate() {
                        let taps = LinearTaps::at(xj, last);
                        for ch in 0..c {
                            let sig = &signals[ch * l..(ch + 1) * l];
                            dst[ch * k + j] = taps.mix(|t| sig[t]);
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((m, c, k))))
    }
}

/// The sampler's warp uncertainty in one parallel pass: U(b, 0, y, x) = mean over the
/// channels of |l / 255 - warp(r / 255)(x - disp)|, with sample1d's linear taps and
/// candle's arithmetic (divisions as affines by the f32 reciprocal, the mean a sum from zero
/// in channel order times 1 / C), so equal to ops::warp_uncertainty's composition, which
/// made six image-sized tensors on the calling thread per sampler step. img_l, img_r (B,
/// C, H, W), disp (B, 1, H, W); None off the CPU or in another dtype.
pub fn warp_uncertainty(img_l: &Tensor, img_r: &Tensor, disp: &Tensor) -> Result<Option<Tensor>> {
    let (b, c, h, w) = img_l.dims4()?;
    if !(cpu_f32(img_l) && cpu_f32(img_r) && cpu_f32(disp))
        || img_r.dims() != img_l.dims()
        || disp.dims() != [b, 1, h, w]
        || b * c * h * w == 0
    {
        return Ok(None);
    }
    Ok(Some(img_l.contiguous()?.apply_op3_no_bwd(
        &img_r.contiguous()?,
        &disp.contiguous()?,
        &WarpUncertainty,
    )?))
}

struct WarpUncertainty;

impl CustomOp3 for WarpUncertainty {
    fn name(&self) -> &'static str {
        "stereoflow-warp-uncertainty"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [il, ir, disp] = f32_inputs(
            "stereoflow-warp-uncertainty",
            [(s1, l1), (s2, l2), (s3, l3)],
        )?;
        let (b, c, h, w) = l1.shape().dims4()?;
        let inv255 = (1.0 / 255.0f64) as f32;
        let inv_c = (1.0 / c as f64) as f32;
        let last = (w - 1) as f32;
        // SAFETY: each task writes every pixel of its row.
        let out = unsafe {
            fastmath::par_written(b * h * w, w, |row, dst| {
                let (bi, y) = (row / h, row % h);
                for (x, u) in dst.iter_mut().enumerate() {
                    let taps = LinearTaps::at(x as f32 - disp[row * w + x], last);
                    let mut sum = 0.0f32;
                    for ch in 0..c {
                        let at = ((bi * c + ch) * h + y) * w;
                        let warped = taps.mix(|t| ir[at + t] * inv255 + 0.0);
                        sum += (il[at + x] * inv255 + 0.0 - warped).abs();
                    }
                    u.write(sum * inv_c + 0.0);
                }
            })
        };
        Ok((CpuStorage::F32(out), Shape::from((b, 1, h, w))))
    }
}

/// Mean over the k x k window centred on each pixel (k odd), over the in-bounds pixels only
/// (reference ops.box_mean: avg_pool2d, stride 1, padding k/2, count_include_pad=False).
/// x (B, C, H, W) f32 or f64, any device (computed on the host: a few image-sized planes per
/// sampler step). Separable running sums in f64, so O(1) per pixel at any k.
pub fn box_mean(x: &Tensor, k: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if k.is_multiple_of(2) || !matches!(x.dtype(), DType::F32 | DType::F64) {
        candle_core::bail!(
            "box_mean: window {k} on {:?} (odd windows of f32 or f64 only)",
            x.dtype()
        );
    }
    let plane = h * w;
    let src = x.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let mut out = vec![0.0f64; b * c * plane];
    out.par_chunks_mut(plane.max(1))
        .zip(src.par_chunks(plane.max(1)))
        .for_each(|(dst, img)| box_mean_plane(img, h, w, k / 2, dst));
    Tensor::from_vec(out, (b, c, h, w), &Device::Cpu)?
        .to_dtype(x.dtype())?
        .to_device(x.device())
}

/// ops::local_normalize(I / 255) computed in f64 on the host and stored in f32, (B, C, H, W):
/// the images ops::lk_step reads, made once per sampler run, each plane streamed band by band
/// from the f32 image (no f64 copy of it, no plane-sized temporaries). None off the CPU or in
/// another dtype.
pub fn lk_normalize(img: &Tensor, window: usize, floor: f64) -> Result<Option<Tensor>> {
    let (b, c, h, w) = img.dims4()?;
    if !cpu_f32(img) || b * c * h * w == 0 || window.is_multiple_of(2) {
        return Ok(None);
    }
    Ok(Some(img.contiguous()?.apply_op1_no_bwd(&LkNormalize {
        r: window / 2,
        floor,
    })?))
}

struct LkNormalize {
    r: usize,
    floor: f64,
}

impl CustomOp1 for LkNormalize {
    fn name(&self) -> &'static str {
        "stereoflow-lk-normalize"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [img] = f32_inputs("stereoflow-lk-normalize", [(s, l)])?;
        let (_, _, h, w) = l.shape().dims4()?;
        let (plane, floor2) = (h * w, self.floor * self.floor);
        let mut out = vec![0.0f32; img.len()];
        out.par_chunks_mut(plane)
            .zip(img.par_chunks(plane))
            .for_each(|(dst, src)| {
                let value = |i: usize| src[i] as f64 / 255.0;
                par_bands(dst, h, w, |rows, out| {
                    let y0 = rows.start;
                    // The means of I and of I^2 over each window.
                    box_mean_band(
                        (h, w, self.r, 2),
                        rows,
                        |y, row| {
                            let (v, q) = row.split_at_mut(w);
                            for x in 0..w {
                                let a = value(y * w + x);
                                (v[x], q[x]) = (a, a * a);
                            }
                        },
                        |y, means| {
                            let (m, q) = means.split_at(w);
                            let o = &mut out[(y - y0) * w..(y - y0 + 1) * w];
                            for x in 0..w {
                                let var = (q[x] - m[x] * m[x]).max(0.0);
                                let n = (value(y * w + x) - m[x]) / (var + floor2).sqrt();
                                o[x] = n as f32;
                            }
                        },
                    );
                });
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// The LK step and confidence of ops::lk_features, (B, 2, H, W) f32, in one host pass in f64
/// from the normalised images `nl`, `nr` (B, C, H, W) f32 (lk_normalize): the composition
/// made some forty image-sized f64 tensors per call (0.26 s of a 1 s Motorcycle run on one
/// thread). disp (B, 1, H, W) f32. None off the CPU or in other dtypes.
pub fn lk_step(
    nl: &Tensor,
    nr: &Tensor,
    disp: &Tensor,
    window: usize,
    eps: f64,
    clamp: f64,
) -> Result<Option<Tensor>> {
    let (b, c, h, w) = nl.dims4()?;
    if !(cpu_f32(nl) && cpu_f32(nr) && cpu_f32(disp))
        || nr.dims() != nl.dims()
        || disp.dims() != [b, 1, h, w]
        || b * c * h * w == 0
        || window.is_multiple_of(2)
    {
        return Ok(None);
    }
    Ok(Some(nl.contiguous()?.apply_op3_no_bwd(
        &nr.contiguous()?,
        &disp.contiguous()?,
        &LkStep { window, eps, clamp },
    )?))
}

struct LkStep {
    window: usize,
    eps: f64,
    clamp: f64,
}

impl CustomOp3 for LkStep {
    fn name(&self) -> &'static str {
        "stereoflow-lk-step"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [nl, nr, d] = f32_inputs("stereoflow-lk-step", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (b, c, h, w) = l1.shape().dims4()?;
        let plane = h * w;
        let (r, eps, clamp) = (self.window / 2, self.eps, self.clamp);
        let last = (w - 1) as f64;
        // sample1d along the row at pos: taps floor(pos), floor(pos) + 1, zero outside.
        let sample = |row: &[f32], pos: f64| {
            let f = pos.floor();
            let a = pos - f;
            let tap = |i: f64| {
                if i >= 0.0 && i <= last {
                    row[i as usize] as f64
                } else {
                    0.0
                }
            };
            (1.0 - a) * tap(f) + a * tap(f + 1.0)
        };
        let mut out = vec![0.0f32; b * 2 * plane];
        out.par_chunks_mut(2 * plane)
            .enumerate()
            .for_each(|(bi, o)| {
                let (steps, confs) = o.split_at_mut(plane);
                steps
                    .par_chunks_mut(BAND_ROWS * w)
                    .zip(confs.par_chunks_mut(BAND_ROWS * w))
                    .enumerate()
                    .for_each(|(band, (step, conf))| {
                        let rows = band_rows(band, h);
                        let y0 = rows.start;
                        box_mean_band(
                            (h, w, r, 2),
                            rows,
                            // Per pixel of row y: sum_c r g, then sum_c g^2.
                            |y, row| {
                                let (rg, gg) = row.split_at_mut(w);
                                for x in 0..w {
                                    let dx = d[bi * plane + y * w + x] as f64;
                                    let (mut srg, mut sgg) = (0.0f64, 0.0f64);
                                    for ch in 0..c {
                                        let at = ((bi * c + ch) * h + y) * w;
                                        let row = &nr[at..at + w];
                                        let res = nl[at + x] as f64 - sample(row, x as f64 - dx);
                                        let g = sample(row, x as f64 - (dx - 0.5))
                                            - sample(row, x as f64 - (dx + 0.5));
                                        srg += res * g;
                                        sgg += g * g;
                                    }
                                    (rg[x], gg[x]) = (srg, sgg);
                                }
                            },
                            |y, means| {
                                let (a, bb) = means.split_at(w);
                                let at = (y - y0) * w;
                                for x in 0..w {
                                    step[at + x] =
                                        (-a[x] / (bb[x] + eps)).clamp(-clamp, clamp) as f32;
                                    conf[at + x] = (bb[x] / (bb[x] + 1.0)) as f32;
                                }
                            },
                        );
                    });
            });
        Ok((CpuStorage::F32(out), Shape::from((b, 2, h, w))))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::Device;

    pub(crate) use crate::testing::{max_diff, values};

    /// box_mean against a direct loop over each window's in-bounds pixels: windows larger
    /// than the image, one-pixel images, several planes.
    #[test]
    fn box_mean_matches_a_direct_window_mean() {
        let dev = Device::Cpu;
        for (seed, &(b, c, h, w, k)) in [
            (2, 3, 9, 13, 7),
            (1, 1, 1, 1, 3),
            (1, 2, 4, 3, 7),
            (1, 1, 20, 6, 1),
            (3, 1, 5, 31, 5),
            (1, 1, 2, 40, 9),
        ]
        .iter()
        .enumerate()
        {
            let v = values(b * c * h * w, seed as u64 + 300);
            let x = Tensor::from_vec(v.clone(), (b, c, h, w), &dev).unwrap();
            let got = box_mean(&x, k)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let r = (k / 2) as isize;
            for q in 0..b * c {
                for y in 0..h as isize {
                    for xx in 0..w as isize {
                        let (mut sum, mut n) = (0.0f64, 0);
                        for yy in (y - r).max(0)..(y + r + 1).min(h as isize) {
                            for xs in (xx - r).max(0)..(xx + r + 1).min(w as isize) {
                                sum += v[q * h * w + yy as usize * w + xs as usize] as f64;
                                n += 1;
                            }
                        }
                        let want = (sum / n as f64) as f32;
                        let g = got[q * h * w + y as usize * w + xx as usize];
                        assert!(
                            (g - want).abs() <= 1e-6,
                            "{g} vs {want} at {q} {y} {xx} (case {:?})",
                            (b, c, h, w, k)
                        );
                    }
                }
            }
        }
        assert!(box_mean(&Tensor::zeros((1, 1, 4, 4), DType::F32, &dev).unwrap(), 4).is_err());
    }

    #[test]
    fn sample1d_matches_the_candle_composition() {
        let dev = Device::Cpu;
        for (seed, &(m, c, l, k)) in [(7, 3, 10, 9), (1, 1, 1, 4), (20, 2, 33, 18), (5, 4, 2, 3)]
            .iter()
            .enumerate()
        {
            let v = Tensor::from_vec(values(m * c * l, seed as u64 + 1), (m, c, l), &dev).unwrap();
            // Positions from well outside on both sides through the signal, plus NaN.
            let mut xs: Vec<f32> = values(m * k, seed as u64 + 50)
                .iter()
                .map(|u| u * (l as f32 + 3.0) + l as f32 / 2.0)
                .collect();
            xs[0] = f32::NAN;
            let n = xs.len();
            xs[1 % n] = (l - 1) as f32; // exactly the last tap
            let x = Tensor::from_vec(xs, (m, k), &dev).unwrap();
            let want = sample1d_composed(&v, &x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let got = sample1d(&v, &x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    g == w || (g.is_nan() && w.is_nan()),
                    "{g} vs {w} (case {:?})",
                    (m, c, l, k)
                );
            }
        }
    }

    #[test]
    fn conv_transpose2d_matches_candle_over_random_shapes() {
        let dev = Device::Cpu;
        // (n, cin, cout, h, w, k, padding, stride): DPT's k4 s4 and k2 s2, the hourglass' k4 s2 p1, odd ones.
        let cases = [
            (1, 6, 4, 5, 7, 4, 0, 4),
            (2, 5, 3, 6, 4, 2, 0, 2),
            (1, 8, 6, 7, 9, 4, 1, 2),
            (1, 3, 2, 4, 4, 3, 1, 1),
            (1, 4, 5, 3, 8, 3, 0, 3),
        ];
        for (i, &(n, cin, cout, h, w, k, p, s)) in cases.iter().enumerate() {
            let seed = 300 + i as u64;
            let x = Tensor::from_vec(values(n * cin * h * w, seed), (n, cin, h, w), &dev).unwrap();
            let wt = Tensor::from_vec(
                values(cin * cout * k * k, seed + 1),
                (cin, cout, k, k),
                &dev,
            )
            .unwrap();
            let b = Tensor::from_vec(values(cout, seed + 2), cout, &dev).unwrap();
            let want = x
                .conv_transpose2d(&wt, p, 0, s, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap())
                .unwrap();
            let got = conv_transpose2d(&x, &wt, Some(&b), p, s).unwrap();
            assert_eq!(got.dims(), want.dims(), "case {i}");
            let diff = max_diff(&got, &want);
            assert!(diff <= 1e-5, "case {i}: max diff {diff}");
        }
    }

    /// (n, cin, cout, h, w, kh, kw, padding, stride): the model's shapes and odd ones, shared
    /// by the f32 and the bf16 (amx.rs) convolution tests.
    pub(crate) type ConvCase = (
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
    );
    pub(crate) const CONV_CASES: [ConvCase; 11] = [
        (1, 3, 8, 17, 23, 7, 7, 3, 2),
        (2, 5, 4, 9, 11, 3, 3, 1, 1),
        (1, 8, 16, 13, 6, 3, 3, 1, 2),
        (1, 4, 6, 7, 9, 1, 1, 0, 1),
        (2, 40, 24, 33, 41, 1, 1, 0, 1),
        (1, 6, 3, 10, 12, 1, 5, 2, 1),
        (1, 6, 3, 12, 10, 5, 1, 2, 1),
        (3, 2, 2, 5, 5, 3, 3, 0, 1),
        (1, 7, 5, 8, 8, 4, 4, 1, 2),
        (1, 3, 2, 9, 14, 3, 3, 2, 3),
        (1, 130, 70, 20, 30, 3, 3, 1, 1),
    ];

    #[test]
    fn matches_candle_conv2d_over_random_shapes() {
        let dev = Device::Cpu;
        let mut seed = 1;
        // Several column blocks, on the gathered (few channels) and the per-tap path; small
        // maps with many output channels (split into 64-row parts and a remainder).
        // Winograd for 3x3 stride 1 where the channels' harmonic mean is >= 20; else below 32
        // output channels the direct path (odd channel counts leave a partial block of 8, odd
        // widths a partial strip of 16); 32 and more the gathered GEMM (few input channels) or
        // the per-tap GEMMs.
        let blocks = [
            (1, 4, 8, 70, 90, 3, 3, 1, 1),
            (2, 32, 16, 60, 80, 3, 3, 1, 2),
            (1, 32, 200, 9, 11, 3, 3, 1, 1),
            (2, 24, 130, 6, 7, 3, 3, 1, 2),
            (1, 12, 21, 15, 37, 3, 3, 1, 1),
            (1, 3, 40, 17, 23, 7, 7, 3, 2),
            (1, 8, 33, 13, 6, 3, 3, 1, 2),
            (1, 20, 32, 19, 21, 3, 3, 1, 2),
            // Few outputs from many inputs x taps: exactly DIRECT_MAX_INPUTS (direct), past it
            // the GEMMs again.
            (1, 72, 2, 9, 11, 3, 3, 1, 1),
            (1, 80, 2, 9, 11, 3, 3, 1, 1),
            // Strided 1x1 (gathered, then one GEMM): even and odd sizes, strides 2 and 3.
            (2, 16, 40, 30, 13, 1, 1, 0, 2),
            (1, 64, 96, 17, 23, 1, 1, 0, 2),
            (1, 5, 7, 9, 8, 1, 1, 0, 3),
            (1, 3, 4, 1, 1, 1, 1, 0, 2),
            // Winograd (harmonic mean of the channels >= 20), odd sizes.
            (1, 48, 64, 13, 17, 3, 3, 1, 1),
        ];
        for &(n, cin, cout, h, w, kh, kw, p, s) in CONV_CASES.iter().chain(&blocks) {
            seed += 1;
            let x = Tensor::from_vec(values(n * cin * h * w, seed), (n, cin, h, w), &dev).unwrap();
            let wt = Tensor::from_vec(
                values(cout * cin * kh * kw, seed + 100),
                (cout, cin, kh, kw),
                &dev,
            )
            .unwrap();
            let b = Tensor::from_vec(values(cout, seed + 200), cout, &dev).unwrap();
            let want = x
                .conv2d(&wt, p, s, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap())
                .unwrap();
            // A non-contiguous input too (a transposed view made square-compatible).
            let xt = x
                .transpose(2, 3)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(2, 3)
                .unwrap();
            for input in [&x, &xt] {
                let got = conv2d(input, &wt, Some(&b), p, s).unwrap();
                assert_eq!(
                    got.dims(),
                    want.dims(),
                    "case {:?}",
                    (n, cin, cout, h, w, kh, kw, p, s)
                );
                let diff = max_diff(&got, &want);
                let scale = want
                    .abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(
                    diff <= 1e-5 * scale.max(1.0),
                    "case {:?}: max diff {diff}",
                    (n, cin, cout, h, w, kh, kw, p, s)
                );
            }
            // The fused ReLU equals ReLU after the convolution.
            let relu = conv2d_act(&x, &wt, Some(&b), p, s, true).unwrap();
            let diff = max_diff(&relu, &want.relu().unwrap());
            let scale = max_diff(&want, &want.zeros_like().unwrap());
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "relu case {:?}: {diff}",
                (n, cin, cout, h, w, kh, kw, p, s)
            );
            let no_bias = conv2d(&x, &wt, None, p, s).unwrap();
            let want_nb = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let diff = max_diff(&no_bias, &want_nb);
            assert!(diff <= 1e-5 * scale.max(1.0), "no-bias case: {diff}");
        }
    }

    /// The f32 attention kernel against candle's softmax(q k^T) v, with several row blocks
    /// per head (long keys), keys and values of other lengths and widths than the queries,
    /// a single query row, and a strided query view.
    #[test]
    fn attention_matches_the_composition() {
        let dev = Device::Cpu;
        let mut seed = 900;
        // (b, heads, l, d, lk, dv)
        for &(b, h, l, d, lk, dv) in &[
            (1, 2, 37, 16, 37, 16),
            (2, 3, 150, 32, 4000, 32),
            (1, 1, 1, 8, 5, 8),
            (1, 2, 200, 24, 130, 20),
        ] {
            seed += 1;
            let q = Tensor::from_vec(values(b * h * l * d, seed), (b, h, l, d), &dev).unwrap();
            let k =
                Tensor::from_vec(values(b * h * lk * d, seed + 1), (b, h, lk, d), &dev).unwrap();
            let v =
                Tensor::from_vec(values(b * h * lk * dv, seed + 2), (b, h, lk, dv), &dev).unwrap();
            let q = (q * 3.0).unwrap(); // peaked rows, where the max-subtraction matters
            let want = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t().unwrap()).unwrap())
                .unwrap()
                .matmul(&v)
                .unwrap();
            let qt = q
                .transpose(2, 3)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(2, 3)
                .unwrap();
            let direct = q
                .apply_op3_no_bwd(&k, &v, &Attention { bf16: false })
                .unwrap();
            let strided = attention(&qt, &k, &v).unwrap().unwrap();
            for out in [direct, strided] {
                let diff = max_diff(&out, &want);
                assert!(
                    diff <= 2e-6,
                    "case {:?}: max diff {diff}",
                    (b, h, l, d, lk, dv)
                );
            }
        }
    }

    /// The online softmax over key chunks against candle's softmax(q k^T) v: random shapes,
    /// chunks from one key to all but one, a last chunk shorter than the others, peaked
    /// rows whose max arrives late; and a call over 16k keys, which takes the chunked path.
    #[test]
    fn attention_by_key_chunks_matches_the_composition() {
        let dev = Device::Cpu;
        // Shapes drawn from the deterministic values: below(n) is in 0..n.
        let draws = values(24 * 8, 77);
        let mut next = draws.iter();
        let mut below = |n: usize| ((next.next().unwrap() + 1.0) / 2.0 * n as f32) as usize % n;
        let composed = |q: &Tensor, k: &Tensor, v: &Tensor| {
            candle_nn::ops::softmax_last_dim(&q.matmul(&k.t().unwrap()).unwrap())
                .unwrap()
                .matmul(v)
                .unwrap()
        };
        for case in 0..24u64 {
            let (h, l, d) = (1 + below(3), 1 + below(40), 1 + below(24));
            let (lk, dv) = (1 + below(300), 1 + below(24));
            let rows = 1 + below(l);
            let chunk = [1, 1 + below(lk), lk.saturating_sub(1).max(1)][case as usize % 3];
            let seed = 1000 + 3 * case;
            let q = (Tensor::from_vec(values(h * l * d, seed), (1, h, l, d), &dev).unwrap() * 4.0)
                .unwrap();
            let k = Tensor::from_vec(values(h * lk * d, seed + 1), (1, h, lk, d), &dev).unwrap();
            let v = Tensor::from_vec(values(h * lk * dv, seed + 2), (1, h, lk, dv), &dev).unwrap();
            let want = composed(&q, &k, &v);
            let [qs, ks, vs] =
                [&q, &k, &v].map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let got = attention_f32_blocks(&qs, &ks, &vs, (h, l, lk, d, dv), rows, chunk);
            let got = Tensor::from_vec(got, (1, h, l, dv), &dev).unwrap();
            let diff = max_diff(&got, &want);
            assert!(
                diff <= 2e-6,
                "case {:?}: max diff {diff}",
                (h, l, d, lk, dv, rows, chunk)
            );
        }
        // Over 16k keys: the op itself chunks them.
        let (l, d, lk) = (9, 8, 17_000);
        let q = (Tensor::from_vec(values(l * d, 5), (1, 1, l, d), &dev).unwrap() * 4.0).unwrap();
        let k = Tensor::from_vec(values(lk * d, 6), (1, 1, lk, d), &dev).unwrap();
        let v = Tensor::from_vec(values(lk * d, 7), (1, 1, lk, d), &dev).unwrap();
        let got = attention(&q, &k, &v).unwrap().unwrap();
        let diff = max_diff(&got, &composed(&q, &k, &v));
        assert!(diff <= 2e-6, "17000 keys: max diff {diff}");
    }

    /// Convolving a band of output rows at a time (down to one row per band, where every
    /// band's planes start mid-image and reach past its end) gives the whole image's result.
    #[test]
    fn bands_of_rows_match_the_whole_image() {
        let mut seed = 500;
        let tall = [
            (1, 20, 8, 45, 13, 3, 3, 1, 1),
            (2, 3, 5, 31, 9, 7, 7, 3, 2),
            (1, 16, 4, 26, 7, 1, 5, 2, 1),
            (1, 16, 4, 26, 7, 5, 1, 2, 1),
            // Per-tap GEMMs (16+ channels) at stride 2, 3x3 and 1x1 (the encoders' downsampling),
            // on the direct path (fewer than 32 outputs) and the GEMMs.
            (1, 20, 8, 31, 13, 3, 3, 1, 2),
            (2, 16, 8, 30, 13, 1, 1, 0, 2),
            (1, 20, 40, 31, 13, 3, 3, 1, 2),
            (1, 5, 36, 29, 11, 3, 3, 1, 1),
            // Winograd (3x3 stride 1, harmonic mean of the channels >= 20): bands of whole tiles.
            (1, 48, 50, 29, 13, 3, 3, 1, 1),
        ];
        for &(n, cin, cout, h, w, kh, kw, p, s) in CONV_CASES.iter().chain(&tall) {
            seed += 1;
            let x = values(n * cin * h * w, seed);
            let wt = values(cout * cin * kh * kw, seed + 100);
            let b = values(cout, seed + 200);
            let whole = conv_taps(
                &x,
                &wt,
                &b,
                (n, cin, h, w),
                (cout, kh, kw),
                p,
                s,
                true,
                usize::MAX,
            );
            let hout = (h + 2 * p - kh) / s + 1;
            let wq = (w + 2 * p).div_ceil(s);
            // One row, two rows and a third of the rows per band.
            for rows in [1, 2, hout.div_ceil(3)] {
                let band_floats = (rows + (kh - 1) / s + 1) * s * s * cin * wq;
                let banded = conv_taps(
                    &x,
                    &wt,
                    &b,
                    (n, cin, h, w),
                    (cout, kh, kw),
                    p,
                    s,
                    true,
                    band_floats,
                );
                let diff = whole
                    .iter()
                    .zip(&banded)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(
                    diff <= 1e-5,
                    "case {:?}, {rows} rows per band: max diff {diff}",
                    (n, cin, cout, h, w, kh, kw, p, s)
                );
            }
        }
    }

    /// The convolution written over its own input gives the new-buffer result bit for bit:
    /// one band, bands of 1-3 rows (at least the padding: 1x1, 3x3, 5x5, 7x7 kernels), batch
    /// of two, the direct path (few channels), the tap GEMMs (32 channels, 5x5) and Winograd
    /// (20 and 40),
    /// with and without ReLU; the public entry (conv2d_in_place) too, and a shape it cannot
    /// keep falls back.
    #[test]
    fn in_place_matches_the_new_buffer() {
        let mut seed = 1500;
        // (n, c, h, w, k)
        for &(n, c, h, w, k) in &[
            (1, 8, 9, 13, 3),
            (2, 20, 11, 7, 3),
            (1, 32, 10, 9, 5),
            (1, 40, 10, 9, 3),
            (1, 16, 12, 10, 5),
            (2, 6, 13, 9, 7),
            (1, 33, 5, 6, 1),
            (1, 4, 1, 1, 3),
        ] {
            seed += 1;
            let p = (k - 1) / 2;
            let x = values(n * c * h * w, seed);
            let wt = values(c * c * k * k, seed + 100);
            let b = values(c, seed + 200);
            let wq = w + 2 * p;
            for relu in [false, true] {
                let want = conv_taps(&x, &wt, &b, (n, c, h, w), (c, k, k), p, 1, relu, usize::MAX);
                for rows in [1, 2, 3, h] {
                    let band_floats = (rows + k) * c * wq;
                    let mut y = x.clone();
                    let fresh = conv_taps_io(
                        Io::InPlace(&mut y),
                        conv_path(c, c, (k, k), 1),
                        &wt,
                        None,
                        &b,
                        (n, c, h, w),
                        (c, k, k),
                        p,
                        1,
                        relu,
                        band_floats,
                    );
                    assert!(fresh.is_empty());
                    assert_eq!(
                        y,
                        want,
                        "case {:?}, relu {relu}, {rows} rows per band",
                        (n, c, h, w, k)
                    );
                }
            }
            let dev = Device::Cpu;
            let xt = Tensor::from_vec(x.clone(), (n, c, h, w), &dev).unwrap();
            let wtt = Tensor::from_vec(wt.clone(), (c, c, k, k), &dev).unwrap();
            let bt = Tensor::from_vec(b.clone(), c, &dev).unwrap();
            let want = conv2d_act(&xt, &wtt, Some(&bt), p, 1, true)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let got = conv2d_in_place(xt.copy().unwrap(), &wtt, Some(&bt), p, true, None)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(got, want, "conv2d_in_place, case {:?}", (n, c, h, w, k));
        }
        // Fewer outputs than inputs: a new buffer of the right shape.
        let dev = Device::Cpu;
        let xt = Tensor::from_vec(values(2 * 6 * 6, 1), (1, 2, 6, 6), &dev).unwrap();
        let wt = Tensor::from_vec(values(2 * 3 * 3, 2), (1, 2, 3, 3), &dev).unwrap();
        assert_eq!(
            conv2d_in_place(xt, &wt, None, 1, false, None)
                .unwrap()
                .dims(),
            &[1, 1, 6, 6]
        );
    }

    /// The row-blocked f32 linear layer against candle's matmul plus bias, over shapes with
    /// one and several blocks (a partial last one), batched inputs and no bias.
    #[test]
    fn f32_linear_matches_candle() {
        let dev = Device::Cpu;
        let packed = PackedWeights::new();
        for (seed, &(lead, rows, inner, out)) in [
            (1, 128, 16, 24),
            (2, 200, 33, 7),
            (1, 1000, 64, 96),
            (3, 50, 8, 8),
        ]
        .iter()
        .enumerate()
        {
            let x = Tensor::from_vec(
                values(lead * rows * inner, seed as u64 + 1),
                (lead, rows, inner),
                &dev,
            )
            .unwrap();
            let wt =
                Tensor::from_vec(values(inner * out, seed as u64 + 2), (inner, out), &dev).unwrap();
            let b = Tensor::from_vec(values(out, seed as u64 + 3), out, &dev).unwrap();
            for bias in [Some(&b), None] {
                let want = x.broadcast_matmul(&wt).unwrap();
                let want = match bias {
                    Some(b) => want.broadcast_add(b).unwrap(),
                    None => want,
                };
                let got = linear(&x, &wt, bias, &packed).unwrap();
                assert_eq!(got.dims(), want.dims());
                let d = max_diff(&got, &want);
                assert!(
                    d <= 1e-5 * (inner as f32).sqrt(),
                    "{:?}: {d}",
                    (lead, rows, inner, out)
                );
            }
        }
    }

    /// An f32 convolution with its weights kept in its path's layout (a layer's ConvCache:
    /// tap-major for a 5x5 kernel, Winograd's for a 3x3 one) gives exactly what the per-call
    /// reordering gives, fresh and in place, on the first call and once cached; weights of
    /// another shape or path are not used, and a cache filled by another weight tensor is
    /// refused.
    #[test]
    fn f32_conv_with_cached_weights_matches_per_call() {
        let dev = Device::Cpu;
        let (n, c, h, w) = (2, 48, 9, 11);
        let x = Tensor::from_vec(values(n * c * h * w, 3), (n, c, h, w), &dev).unwrap();
        let b = Tensor::from_vec(values(c, 5), c, &dev).unwrap();
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (k, path) in [(5, ConvPath::TapGemm), (3, ConvPath::Winograd)] {
            assert_eq!(conv_path(c, c, (k, k), 1), path);
            let p = (k - 1) / 2;
            let wt = Tensor::from_vec(values(c * c * k * k, 4), (c, c, k, k), &dev).unwrap();
            let per_call = flat(conv2d_with(&x, &wt, Some(&b), p, 1, true, None).unwrap());
            let cache = ConvCache::default();
            for _ in 0..2 {
                assert_eq!(
                    flat(conv2d_with(&x, &wt, Some(&b), p, 1, true, Some(&cache)).unwrap()),
                    per_call
                );
                let y = (x.clone() * 1.0).unwrap(); // a buffer of its own
                assert_eq!(
                    flat(conv2d_in_place(y, &wt, Some(&b), p, true, Some(&cache)).unwrap()),
                    per_call
                );
            }
            assert_eq!(
                (
                    cache.tap_major.get().is_some(),
                    cache.winograd.get().is_some()
                ),
                (path == ConvPath::TapGemm, path == ConvPath::Winograd)
            );
            // Another layer's weights: another shape in this path's layout, or the other path's.
            let others = [
                F32Weights::TapMajor(std::sync::Arc::new(TapMajor::new(
                    &values(c * c * 49, 6),
                    (c, c, 7, 7),
                ))),
                F32Weights::Winograd(std::sync::Arc::new(WinogradWeights::new(
                    &values(c * 2 * c * 9, 6),
                    (2 * c, c, 3, 3),
                ))),
                match path {
                    ConvPath::TapGemm => F32Weights::Winograd(std::sync::Arc::new(
                        WinogradWeights::new(&values(c * c * 9, 6), (c, c, 3, 3)),
                    )),
                    _ => F32Weights::TapMajor(std::sync::Arc::new(TapMajor::new(
                        &values(c * c * 9, 6),
                        (c, c, 3, 3),
                    ))),
                },
            ];
            for other in others {
                let op = TapGemmConv {
                    padding: p,
                    stride: 1,
                    weight_shape: (c, c, k, k),
                    bf16: false,
                    prepared: None,
                    f32_weights: Some(other),
                    relu: true,
                };
                assert_eq!(flat(x.apply_op3_no_bwd(&wt, &b, &op).unwrap()), per_call);
            }
            let wt7 = Tensor::from_vec(values(c * c * 49, 7), (c, c, 7, 7), &dev).unwrap();
            let shared = if path == ConvPath::TapGemm {
                conv2d_with(&x, &wt7, Some(&b), 3, 1, true, Some(&cache))
            } else {
                conv2d_with(
                    &x,
                    &Tensor::zeros((2 * c, c, 3, 3), DType::F32, &dev).unwrap(),
                    None,
                    1,
                    1,
                    true,
                    Some(&cache),
                )
            };
            assert!(shared.is_err());
        }
    }

    /// Which path the engine picks for the shapes the thresholds were measured on.
    #[test]
    fn conv_path_follows_the_measured_thresholds() {
        let path = |cout, cin, k, s| conv_path(cout, cin, (k, k), s);
        assert_eq!(path(32, 96, 3, 1), ConvPath::Winograd, "the GRUs' 96 -> 32");
        assert_eq!(path(32, 112, 3, 1), ConvPath::Winograd);
        assert_eq!(
            path(31, 48, 3, 1),
            ConvPath::Winograd,
            "Winograd before the direct loops"
        );
        assert_eq!(path(32, 32, 3, 1), ConvPath::Winograd);
        assert_eq!(path(16, 48, 3, 1), ConvPath::Winograd, "harmonic mean 24");
        assert_eq!(
            path(16, 16, 3, 1),
            ConvPath::Direct,
            "harmonic mean 16 < 20"
        );
        assert_eq!(path(16, 24, 3, 1), ConvPath::Direct, "harmonic mean 19.2");
        assert_eq!(
            path(32, 32, 5, 1),
            ConvPath::TapGemm,
            "32 x 25 > DIRECT_MAX_INPUTS"
        );
        assert_eq!(
            path(8, 72, 3, 1),
            ConvPath::Direct,
            "72 x 9 = DIRECT_MAX_INPUTS"
        );
        assert_eq!(
            path(8, 80, 3, 1),
            ConvPath::TapGemm,
            "past DIRECT_MAX_INPUTS"
        );
        assert_eq!(
            path(32, 96, 3, 2),
            ConvPath::TapGemm,
            "Winograd is stride 1 only"
        );
        assert_eq!(path(48, 8, 3, 1), ConvPath::Gathered);
    }

    /// Winograd F(4x4, 3x3) (the path forced, so below its channel threshold too) against the
    /// per-tap GEMMs it replaces: sizes that are and are not multiples of 4 (part tiles at
    /// the right and bottom), paddings 0-2, one pixel, batches, up to the GRUs' 384 inputs,
    /// several blocks of tiles (256 channels on 40x50) and output-channel splits (cout 65,
    /// 70, 130), fewer outputs than a GEMM tile (24, 31), fresh and in place (bands of 4 rows,
    /// and 6 asked for: rounded to whole tiles; batch of two), with and without ReLU; within
    /// 5e-5 of the output's scale (F(4x4)'s transforms multiply by up to 8 and divide by 24:
    /// about ten times F(2x2)'s rounding).
    #[test]
    fn winograd_matches_the_tap_gemms_over_random_shapes() {
        let mut seed = 2500;
        // (n, cin, cout, h, w, padding)
        let cases = [
            (1, 32, 32, 7, 9, 1),
            (2, 40, 70, 11, 6, 1),
            (1, 33, 65, 5, 5, 0),
            (1, 64, 32, 13, 17, 2),
            (1, 32, 40, 1, 1, 1),
            (1, 48, 130, 2, 3, 1),
            (1, 32, 32, 40, 50, 1),
            (1, 384, 64, 6, 10, 1),
            (3, 32, 256, 3, 4, 1),
            (1, 256, 256, 40, 50, 1),
            (2, 64, 64, 15, 21, 1),
            (1, 48, 31, 9, 13, 1),
            (1, 96, 24, 6, 7, 1),
        ];
        for &(n, cin, cout, h, w, p) in &cases {
            seed += 1;
            let x = values(n * cin * h * w, seed);
            let wt = values(cout * cin * 9, seed + 100);
            let b = values(cout, seed + 200);
            for relu in [false, true] {
                let run = |path| {
                    conv_taps_io(
                        Io::Fresh(&x),
                        path,
                        &wt,
                        None,
                        &b,
                        (n, cin, h, w),
                        (cout, 3, 3),
                        p,
                        1,
                        relu,
                        BAND_FLOATS,
                    )
                };
                let (want, got) = (run(ConvPath::TapGemm), run(ConvPath::Winograd));
                assert_eq!(got.len(), want.len());
                let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
                let diff = want
                    .iter()
                    .zip(&got)
                    .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    diff <= 5e-5 * scale,
                    "case {:?}, relu {relu}: max diff {diff} (scale {scale})",
                    (n, cin, cout, h, w, p)
                );
                if cin == cout && p == 1 {
                    // In place, bands of 4 rows and of 6 asked for (rounded down to 4).
                    for rows in [4, 6] {
                        let mut y = x.clone();
                        conv_taps_io(
                            Io::InPlace(&mut y),
                            ConvPath::Winograd,
                            &wt,
                            None,
                            &b,
                            (n, cin, h, w),
                            (cout, 3, 3),
                            p,
                            1,
                            relu,
                            (rows + 3) * cin * (w + 2),
                        );
                        let diff = y
                            .iter()
                            .zip(&got)
                            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                        assert!(
                            diff <= 5e-5 * scale,
                            "in place, {rows} rows, case {:?}: {diff}",
                            (n, cin, cout, h, w, p)
                        );
                    }
                }
            }
        }
    }

    /// A bf16 convolution with its weights made once (a layer's ConvCache) gives what the
    /// per-call conversion gives, and weights made for another shape are not used.
    #[test]
    fn bf16_conv_with_prepared_weights_matches_per_call() {
        if !crate::amx::available() {
            eprintln!("skipped: this CPU has no AMX");
            return;
        }
        let dev = Device::Cpu;
        let (n, cin, cout, h, w) = (1, 24, 40, 9, 11);
        let x = Tensor::from_vec(values(n * cin * h * w, 3), (n, cin, h, w), &dev).unwrap();
        let wt = Tensor::from_vec(values(cout * cin * 9, 4), (cout, cin, 3, 3), &dev).unwrap();
        let b = Tensor::from_vec(values(cout, 5), cout, &dev).unwrap();
        let run = |prepared: Option<std::sync::Arc<crate::amx::ConvWeights>>| {
            let op = TapGemmConv {
                padding: 1,
                stride: 1,
                weight_shape: (cout, cin, 3, 3),
                bf16: true,
                prepared,
                f32_weights: None,
                relu: true,
            };
            x.apply_op3_no_bwd(&wt, &b, &op)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let per_call = run(None);
        let made = crate::amx::ConvWeights::new(
            &wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            (cout, cin, 3, 3),
        );
        assert_eq!(run(Some(std::sync::Arc::new(made))), per_call);
        // Weights of another layer (other values, other shape) are ignored, not read.
        let other = crate::amx::ConvWeights::new(&values(cout * cin, 6), (cout, cin, 1, 1));
        assert_eq!(run(Some(std::sync::Arc::new(other))), per_call);
        // And the f32 result differs from it only by bf16 rounding.
        let f32_out = conv2d_act(&x, &wt, Some(&b), 1, 1, true)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let diff = f32_out
            .iter()
            .zip(&per_call)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff > 0.0 && diff < 0.1, "bf16 vs f32: {diff}");
    }
}
