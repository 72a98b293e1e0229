//! `stereoflow infer` end to end with the fixture weights (random, from
//! scripts/fixtures/make_fixtures.py): the real Motorcycle pair against the PyTorch
//! reference, every output format, batch forms, and bad input.

use crate::common::*;
use std::path::{Path, PathBuf};
use stereoflow::io;

/// Final disparity: max |rust - reference| in pixels.
const FINAL_TOL_PX: f32 = 1e-3;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn weights() -> String {
    root()
        .join("tests/fixtures/stereoflow-tiny.weights.safetensors")
        .to_string_lossy()
        .into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn motorcycle_every_format_matches_the_reference() {
    let d = tempfile::tempdir().unwrap();
    let moto = root().join("tests/data/motorcycle");
    let out = stereoflow(&[
        "--quiet",
        "infer",
        s(&moto.join("im0.png")),
        s(&moto.join("im1.png")),
        "--weights",
        &weights(),
        "--seed",
        "2024",
        "-o",
        s(d.path()),
        "--format",
        "pfm,exr,png16,npy,color",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let case = candle_core::safetensors::load(
        root().join("tests/fixtures/motorcycle.tiny.case.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let reference = case["final"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let pfm = io::read_disparity(&d.path().join("im0.pfm")).unwrap();
    assert_eq!(pfm.size(), (741, 500));
    let max_diff = max_abs_diff(&pfm.data, &reference);
    assert!(
        max_diff <= FINAL_TOL_PX,
        "PFM differs from the reference by {max_diff} px"
    );
    // The other lossless formats hold the same values; KITTI PNG to 1/256 px.
    for f in ["im0.exr", "im0.npy"] {
        assert_eq!(io::read_disparity(&d.path().join(f)).unwrap(), pfm, "{f}");
    }
    let png = io::read_disparity(&d.path().join("im0.png")).unwrap();
    assert!(png
        .data
        .iter()
        .zip(&pfm.data)
        .all(|(a, b)| (a - b).abs() < 1.0 / 256.0 + 1e-6));
    let color = image::open(d.path().join("im0.color.png")).unwrap();
    assert_eq!((color.width(), color.height()), (741, 500));
    assert_eq!(
        std::fs::read_dir(d.path()).unwrap().count(),
        5,
        "exactly the five outputs"
    );
}

/// The tiny fixture model on the CPU with noise seed `seed`.
fn tiny_engine(seed: u32) -> stereoflow::engine::runner::Engine {
    use stereoflow::engine::runner::{Engine, NoiseSource, WeightsSource};
    Engine::load(
        &WeightsSource::File(weights().into()),
        candle_core::Device::Cpu,
        NoiseSource::Seed(seed),
        None,
    )
    .unwrap()
}

fn small_pair(dir: &Path, name: &str, w: u32, h: u32) -> (PathBuf, PathBuf) {
    let (l, r) = (
        dir.join(name).join("left.png"),
        dir.join(name).join("right.png"),
    );
    write_rgb(&l, w, h);
    write_rgb(&r, w, h);
    (l, r)
}

#[test]
fn batch_by_globs_and_list_named_by_id() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    small_pair(&data, "a", 40, 30);
    small_pair(&data, "b", 40, 30);
    let out = d.path().join("out");
    let l = format!("{}/*/left.png", data.display());
    let r = format!("{}/*/right.png", data.display());
    let o = stereoflow(&[
        "--quiet",
        "infer",
        "--left",
        &l,
        "--right",
        &r,
        "-o",
        s(&out),
        "--weights",
        &weights(),
        "--iters",
        "1,1",
        "--steps",
        "1",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Named by id (never by the parent folder alone): a/left, b/left.
    for id in ["a/left", "b/left"] {
        for ext in ["pfm", "exr"] {
            assert!(out.join(format!("{id}.{ext}")).is_file(), "{id}.{ext}");
        }
    }
    // A list file with explicit ids, one shard of two, then resuming skips done pairs.
    let list = data.join("pairs.txt");
    std::fs::write(
        &list,
        "# left right id\na/left.png a/right.png first\nb/left.png b/right.png second\n",
    )
    .unwrap();
    let out2 = d.path().join("out2");
    let args = [
        "--quiet",
        "infer",
        "--list",
        s(&list),
        "-o",
        s(&out2),
        "--weights",
        &weights(),
        "--iters",
        "1,1",
        "--steps",
        "1",
        "--format",
        "npy",
    ];
    let mut shard0 = args.to_vec();
    shard0.extend(["--shard", "0/2"]);
    assert!(stereoflow(&shard0).status.success());
    assert!(out2.join("first.npy").is_file() && !out2.join("second.npy").exists());
    let stamp = std::fs::metadata(out2.join("first.npy"))
        .unwrap()
        .modified()
        .unwrap();
    let mut resume = args.to_vec();
    resume.push("--skip-existing");
    assert!(stereoflow(&resume).status.success());
    assert!(out2.join("second.npy").is_file());
    assert_eq!(
        std::fs::metadata(out2.join("first.npy"))
            .unwrap()
            .modified()
            .unwrap(),
        stamp,
        "done pair left alone"
    );
}

#[test]
fn ablation_switches_change_the_output() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = small_pair(d.path(), "p", 40, 30);
    let w = weights();
    let run = |extra: &[&str], name: &str| -> Vec<f32> {
        let out = d.path().join(name);
        let mut args = vec![
            "--quiet",
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(&out),
            "--weights",
            &w,
            "--iters",
            "2,2",
            "--format",
            "pfm",
        ];
        args.extend_from_slice(extra);
        let o = stereoflow(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        io::read_disparity(&out.join("left.pfm")).unwrap().data
    };
    let full = run(&[], "full");
    let no_dit = run(&["--no-dit"], "nodit");
    let s1 = run(&["--stage1-only"], "s1");
    let s1_prior = run(&["--stage1-only", "--no-dit"], "s1p");
    assert_ne!(full, no_dit);
    assert_ne!(full, s1);
    assert_ne!(s1, s1_prior);
    let prior2 = run(&["--no-final-dit"], "nofinal");
    assert_ne!(prior2, full);
    assert_ne!(
        prior2, no_dit,
        "stage 2 starts from StereoDiT_1/8's output, not the stage-1 prior"
    );
    // Without the DiT the noise plays no part.
    assert_eq!(no_dit, run(&["--no-dit", "--seed", "5"], "nodit5"));
    assert_ne!(full, run(&["--seed", "5"], "full5"));
}

/// Expects exit 1, an error naming `needle`, and an empty output folder.
fn expect_failure(args: &[&str], out: &Path, needle: &str) {
    let o = stereoflow(args);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.starts_with("error: ") && e.contains(needle),
        "error should name {needle}: {e}"
    );
    if out.is_dir() {
        let left: Vec<_> = std::fs::read_dir(out)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert!(left.is_empty(), "nothing may be written: {left:?}");
    }
}

#[test]
fn bad_input() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = small_pair(d.path(), "p", 40, 30);
    let out = d.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    // Images of different sizes.
    let r2 = d.path().join("small.png");
    write_rgb(&r2, 39, 30);
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&r2),
            "-o",
            s(&out),
            "--weights",
            &weights(),
        ],
        &out,
        "small.png",
    );
    // A missing image and missing weights.
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&d.path().join("nope.png")),
            "-o",
            s(&out),
            "--weights",
            &weights(),
        ],
        &out,
        "nope.png",
    );
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(&out),
            "--weights",
            "/no/such.safetensors",
        ],
        &out,
        "such.safetensors",
    );
    // Truncated weights.
    let bytes = std::fs::read(weights()).unwrap();
    let cut = d.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 100]).unwrap();
    expect_failure(
        &["infer", s(&l), s(&r), "-o", s(&out), "--weights", s(&cut)],
        &out,
        "truncated",
    );
    // Weights of another config: the tiny tensors under the tiny-vit config.
    let tensors = candle_core::safetensors::load(weights(), &candle_core::Device::Cpu).unwrap();
    let vit_cfg =
        std::fs::read_to_string(root().join("weights-spec/configs/stereoflow-tiny-vit.json"))
            .unwrap();
    let other = d.path().join("other.safetensors");
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                t.dims().to_vec(),
                t.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(k, s, b)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let meta = std::collections::HashMap::from([("config".to_string(), vit_cfg)]);
    std::fs::write(&other, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    expect_failure(
        &["infer", s(&l), s(&r), "-o", s(&out), "--weights", s(&other)],
        &out,
        "stereoflow-tiny-vit",
    );
    // An output folder that cannot be created (its parent is a file).
    let blocker = d.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(&blocker.join("out")),
            "--weights",
            &weights(),
        ],
        &out,
        "file/out",
    );
    // Argument mistakes.
    expect_failure(
        &["infer", s(&l), "--weights", &weights()],
        &out,
        "left and a right",
    );
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&r),
            "--weights",
            &weights(),
            "--iters",
            "8",
        ],
        &out,
        "--iters",
    );
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&r),
            "--weights",
            &weights(),
            "--max-disp",
            "100",
            "-o",
            s(&out),
        ],
        &out,
        "multiple of 64",
    );
    expect_failure(
        &[
            "infer",
            s(&l),
            s(&r),
            "--weights",
            &weights(),
            "--device",
            "cuda",
            "-o",
            s(&out),
        ],
        &out,
        // A CUDA build on a machine without a GPU names what is missing instead.
        if cfg!(feature = "cuda") {
            "--device cuda: "
        } else {
            "--device cuda: this build has no CUDA support"
        },
    );
}

#[test]
fn eval_runs_the_model_in_one_pass() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    let (l, _) = small_pair(&data, "a", 40, 30);
    write_pfm(&data.join("a/disp.pfm"), &map_from_fn(40, 30, |_, _| 5.0));
    let save = d.path().join("saved");
    let json = d.path().join("r.json");
    let g = |p: &str| format!("{}/*/{p}", data.display());
    let o = stereoflow(&[
        "--quiet",
        "eval",
        "--dataset",
        "folder",
        "--root",
        s(&data),
        "--left",
        &g("left.png"),
        "--right",
        &g("right.png"),
        "--gt",
        &g("disp.pfm"),
        "--weights",
        &weights(),
        "--iters",
        "1,1",
        "--steps",
        "1",
        "--save-dir",
        s(&save),
        "--json",
        s(&json),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let saved = io::read_disparity(&save.join("a/left.pfm")).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    // The score is that of the saved prediction.
    let epe = saved
        .data
        .iter()
        .map(|d| (d - 5.0).abs() as f64)
        .sum::<f64>()
        / saved.data.len() as f64;
    assert_close(
        v["summary"]["all"]["epe"].as_f64().unwrap(),
        epe,
        1e-4,
        "epe of the saved prediction",
    );
    let _ = l;
}

/// `--noise FILE`: the tiny fixture case's own inputs (integer-valued, so PNG is lossless) and
/// noise give the reference's final disparity.
#[test]
fn noise_from_file_reproduces_the_fixture_case() {
    let d = tempfile::tempdir().unwrap();
    let case_path = root().join("tests/fixtures/stereoflow-tiny.case.safetensors");
    let case = candle_core::safetensors::load(&case_path, &candle_core::Device::Cpu).unwrap();
    let to_png = |name: &str| {
        let t = case[name].squeeze(0).unwrap().permute((1, 2, 0)).unwrap();
        let (h, w, _) = t.dims3().unwrap();
        let v: Vec<u8> = t
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| *x as u8)
            .collect();
        let path = d.path().join(format!("{name}.png"));
        image::RgbImage::from_raw(w as u32, h as u32, v)
            .unwrap()
            .save(&path)
            .unwrap();
        path
    };
    let (l, r) = (to_png("left"), to_png("right"));
    let out = d.path().join("out.pfm");
    let o = stereoflow(&[
        "--quiet",
        "infer",
        s(&l),
        s(&r),
        "-o",
        s(&out),
        "--weights",
        &weights(),
        "--iters",
        "2,2",
        "--steps",
        "2",
        "--noise",
        s(&case_path),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got = io::read_disparity(&out).unwrap();
    let want = case["final"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let max_diff = max_abs_diff(&got.data, &want);
    assert!(max_diff <= FINAL_TOL_PX, "off by {max_diff} px");
    // Noise of another size is refused, naming the file.
    let moto = root().join("tests/data/motorcycle");
    expect_failure(
        &[
            "infer",
            s(&moto.join("im0.png")),
            s(&moto.join("im1.png")),
            "-o",
            s(&d.path().join("x")),
            "--weights",
            &weights(),
            "--noise",
            s(&case_path),
        ],
        &d.path().join("x"),
        "padded size",
    );
}

/// `--scale S`: the model runs on the pair resized by S, and the output is that
/// disparity resized back to the input and multiplied by 1/S (checked against the
/// same steps done by hand with the engine), aligned with the input.
#[test]
fn scale_resizes_the_run_and_maps_back() {
    use stereoflow::engine::runner::{predict_scaled, StageTimes};
    let d = tempfile::tempdir().unwrap();
    let (l, r) = small_pair(d.path(), "p", 96, 64);
    let engine = tiny_engine(0);
    let (li, ri) = io::read_pair(&l, &r).unwrap();
    let mut times = StageTimes::default();
    // Smaller for large images, larger for finer detail: the same resize, run, resize back.
    for (scale, (w, h)) in [(0.5, (48, 32)), (1.5, (144, 96))] {
        let scaled = predict_scaled(&engine, li.clone(), ri.clone(), scale, &mut times).unwrap();
        assert_eq!(scaled.size(), (96, 64));
        let resized = |img: &io::RgbImage| io::RgbImage {
            width: w,
            height: h,
            data: io::resize::bilinear(&img.data, 96, 64, 3, w, h),
        };
        let direct = engine
            .predict(resized(&li), resized(&ri), &mut times)
            .unwrap();
        let want: Vec<f32> = io::resize::bilinear(&direct.data, w, h, 1, 96, 64)
            .iter()
            .map(|v| v * (96.0 / w as f32))
            .collect();
        assert_eq!(scaled.data, want, "--scale {scale}");
    }
    // Through the command line: the output has the input's size; S = 1 is the plain run.
    let out = d.path().join("out");
    let o = stereoflow(&[
        "--quiet",
        "infer",
        s(&l),
        s(&r),
        "-o",
        s(&out),
        "--weights",
        &weights(),
        "--scale",
        "0.5",
        "--format",
        "pfm",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        io::read_disparity(&out.join("left.pfm")).unwrap().size(),
        (96, 64)
    );
    for bad in ["0", "4.5", "-1", "nan", "inf"] {
        let arg = format!("--scale={bad}");
        let o = stereoflow(&[
            "--quiet",
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(&out),
            "--weights",
            &weights(),
            &arg,
        ]);
        assert_eq!(o.status.code(), Some(1), "--scale {bad} accepted");
    }
}

/// `--samples N`: sharing the encoders and the stage-1 prior changes nothing: sample
/// i equals a plain run with seed + i; the written disparity is their mean and the
/// `.std` files their spread.
#[test]
fn samples_share_work_and_match_separate_runs() {
    use stereoflow::engine::runner::StageTimes;
    let d = tempfile::tempdir().unwrap();
    let (l, r) = small_pair(d.path(), "p", 96, 64);
    let (li, ri) = io::read_pair(&l, &r).unwrap();
    let mut times = StageTimes::default();
    let samples = tiny_engine(5)
        .predict_samples(li.clone(), ri.clone(), 3, &mut times)
        .unwrap();
    for (i, sample) in samples.iter().enumerate() {
        let alone = tiny_engine(5 + i as u32)
            .predict(li.clone(), ri.clone(), &mut times)
            .unwrap();
        let worst = max_abs_diff(&sample.data, &alone.data);
        assert!(
            worst <= 1e-4,
            "sample {i} differs from its own run by {worst} px"
        );
    }
    assert!(
        samples[0].data != samples[1].data,
        "different noises give different samples"
    );
    let out = d.path().join("out");
    let o = stereoflow(&[
        "--quiet",
        "infer",
        s(&l),
        s(&r),
        "-o",
        s(&out),
        "--weights",
        &weights(),
        "--seed",
        "5",
        "--samples",
        "3",
        "--format",
        "pfm,npy,color",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (mean, std) =
        stereoflow::engine::samples::reduce(&samples, stereoflow::engine::samples::Reduce::Mean);
    let written = io::read_disparity(&out.join("left.pfm")).unwrap();
    let worst = max_abs_diff(&written.data, &mean.data);
    assert!(worst <= 1e-4, "mean differs by {worst}");
    let spread = io::read_disparity(&out.join("left.std.npy")).unwrap();
    let worst = max_abs_diff(&spread.data, &std.data);
    assert!(worst <= 1e-4, "std differs by {worst}");
    assert!(out.join("left.std.pfm").is_file() && out.join("left.std.color.png").is_file());
    let o = stereoflow(&[
        "--quiet",
        "infer",
        s(&l),
        s(&r),
        "-o",
        s(&out),
        "--weights",
        &weights(),
        "--samples",
        "0",
    ]);
    assert_eq!(o.status.code(), Some(1));
}

/// `--confidence`: `<id>.conf.<ext>` beside each disparity file is the left-right check of
/// the pair's disparity against the mirrored pair's, computed by the library; the disparity
/// itself is the plain run's. `--min-confidence C` makes exactly the pixels below C unknown.
#[test]
fn confidence_beside_each_disparity_and_min_confidence_drops_pixels() {
    use stereoflow::engine::confidence;
    use stereoflow::engine::runner::StageTimes;
    let d = tempfile::tempdir().unwrap();
    let (l, r) = small_pair(d.path(), "p", 96, 64);
    let (li, ri) = io::read_pair(&l, &r).unwrap();
    let engine = tiny_engine(0);
    let mut times = StageTimes::default();
    let disparity = engine.predict(li.clone(), ri.clone(), &mut times).unwrap();
    let (ml, mr) = (confidence::mirror_image(ri), confidence::mirror_image(li));
    let right = confidence::mirror_map(&engine.predict(ml, mr, &mut times).unwrap());
    let want = confidence::left_right(&disparity, &right);
    let w = weights();
    let run = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "--quiet",
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(out),
            "--weights",
            &w,
            "--format",
            "pfm,npy,color",
        ];
        args.extend_from_slice(extra);
        let o = stereoflow(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let out = d.path().join("out");
    run(&out, &["--confidence"]);
    let conf = io::read_disparity(&out.join("left.conf.npy")).unwrap();
    assert!(
        max_abs_diff(&conf.data, &want.data) <= 1e-5,
        "confidence differs"
    );
    assert!(conf.data.iter().all(|c| (0.0..=1.0).contains(c)));
    let written = io::read_disparity(&out.join("left.pfm")).unwrap();
    assert!(
        max_abs_diff(&written.data, &disparity.data) <= 1e-4,
        "disparity changed"
    );
    assert!(out.join("left.conf.pfm").is_file() && out.join("left.conf.color.png").is_file());
    assert!(!out.join("left.std.pfm").exists(), "one sample: no spread");
    // A threshold inside the map's range, so both kinds of pixel occur.
    let mut sorted = want.data.clone();
    sorted.sort_by(f32::total_cmp);
    let min = sorted[sorted.len() / 3];
    let masked_dir = d.path().join("masked");
    run(&masked_dir, &["--min-confidence", &min.to_string()]);
    let masked = io::read_disparity(&masked_dir.join("left.pfm")).unwrap();
    let mut dropped = 0;
    for ((m, d), c) in masked.data.iter().zip(&disparity.data).zip(&want.data) {
        if *c < min {
            assert_eq!(*m, f32::INFINITY);
            dropped += 1;
        } else {
            assert!((m - d).abs() <= 1e-4);
        }
    }
    assert!(dropped > 0 && dropped < masked.data.len(), "{dropped}");
    // Refused before the model runs: nothing is written.
    let refused = |extra: &[&str]| {
        let bad = d.path().join("bad");
        let mut args = vec![
            "--quiet",
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(&bad),
            "--weights",
            &w,
        ];
        args.extend_from_slice(extra);
        let o = stereoflow(&args);
        assert_eq!(o.status.code(), Some(1), "{extra:?} accepted");
        assert!(!bad.exists());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    for bad in ["-0.1", "1.5", "nan"] {
        refused(&[&format!("--min-confidence={bad}")]);
    }
    // Nothing to put a confidence beside.
    let err = refused(&["--confidence", "--format", "ply"]);
    assert!(err.contains("beside a disparity format"), "{err}");
}

/// `--precision bf16` (AMX): the built-in model's disparity on Motorcycle stays within a few
/// hundredths of a pixel of f32 (measured: EPE 2.9363 -> 2.9369 px). On a CPU without AMX the
/// flag is one clear error and nothing is written.
#[test]
fn bf16_precision_stays_close_to_f32() {
    let moto = root().join("tests/data/motorcycle");
    let (l, r) = (moto.join("im0.png"), moto.join("im1.png"));
    let d = tempfile::tempdir().unwrap();
    let (f32_dir, bf16_dir) = (d.path().join("f32"), d.path().join("bf16"));
    let run = |dir: &Path, precision: &str| {
        stereoflow(&[
            "--quiet",
            "infer",
            s(&l),
            s(&r),
            "--scale",
            "0.5",
            "-o",
            s(dir),
            "--format",
            "pfm",
            "--precision",
            precision,
        ])
    };
    let out = run(&bf16_dir, "bf16");
    if !stereoflow::kernels::amx::available() {
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && e.contains("needs a CPU with AMX"),
            "{e}"
        );
        assert!(!bf16_dir.join("im0.pfm").exists());
        return;
    }
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(&f32_dir, "f32");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (a, b) = (
        io::read_disparity(&f32_dir.join("im0.pfm")).unwrap(),
        io::read_disparity(&bf16_dir.join("im0.pfm")).unwrap(),
    );
    assert_eq!(a.size(), b.size());
    let mean = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / a.data.len() as f64;
    assert!(
        mean > 0.0,
        "bf16 ran the same arithmetic as f32: the AMX kernels were not used"
    );
    assert!(mean < 0.02, "bf16 differs from f32 by {mean} px on average");
}
