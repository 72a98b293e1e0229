//! Per-operation timings of the engine's own CPU kernels against candle's ops
//! on the main shapes of stereoflow-s at 960x540, plus the f32 matmul peak.
//! `scripts/bench/bench_ops.py` runs this beside PyTorch on the same shapes.
//!
//!   cargo run --release --example bench_ops -- [--threads N] [--json]
//!
//! Each op runs once to warm up, then `reps` times; the median is reported.

use candle_core::{Device, Tensor};
use std::time::Instant;
use stereoflow::kernels;

// The binary's allocator, so that each op is timed as `stereoflow infer` runs it.
#[global_allocator]
static ALLOC: stereoflow::kernels::alloc::HugePageAlloc = stereoflow::kernels::alloc::HugePageAlloc;

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn randn(shape: &[usize]) -> Tensor {
    Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap()
}

/// Conv3d as the engine did it before `layers::Conv3d`: depth folded into the batch,
/// one 2D convolution per depth tap over every slice, the used slices gathered and summed.
fn per_tap_conv3d(x: &Tensor, w: &Tensor, s: usize, p: usize) -> Tensor {
    let (b, c, d, h, wd) = x.dims5().unwrap();
    let k = w.dim(2).unwrap();
    let folded = x
        .permute((0, 2, 1, 3, 4))
        .unwrap()
        .contiguous()
        .unwrap()
        .reshape((b * d, c, h, wd))
        .unwrap();
    let d_out = (d + 2 * p - k) / s + 1;
    let mut acc: Option<Tensor> = None;
    for kz in 0..k {
        let kernel = w
            .narrow(2, kz, 1)
            .unwrap()
            .squeeze(2)
            .unwrap()
            .contiguous()
            .unwrap();
        let y = kernels::conv2d(&folded, &kernel, None, p, s).unwrap();
        let (_, o, ho, wo) = y.dims4().unwrap();
        let y = y.reshape((b, d, o, ho, wo)).unwrap();
        let slices: Vec<Tensor> = (0..d_out)
            .map(|od| {
                let id = (od * s + kz) as isize - p as isize;
                if id >= 0 && (id as usize) < d {
                    y.narrow(1, id as usize, 1).unwrap()
                } else {
                    Tensor::zeros((b, 1, o, ho, wo), y.dtype(), y.device()).unwrap()
                }
            })
            .collect();
        let y = Tensor::cat(&slices, 1).unwrap();
        acc = Some(match acc {
            Some(a) => (a + y).unwrap(),
            None => y,
        });
    }
    acc.unwrap()
        .permute((0, 2, 1, 3, 4))
        .unwrap()
        .contiguous()
        .unwrap()
}

fn main() {
    // As the CLI runs them (candle's element-wise ops on the calling thread).
    kernels::keep_candle_on_the_pool();
    let args: Vec<String> = std::env::args().collect();
    let threads = args
        .iter()
        .position(|a| a == "--threads")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(2usize);
    let json = args.iter().any(|a| a == "--json");
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .unwrap();
    let mut rows: Vec<(String, f64, f64, f64)> = Vec::new(); // name, gflop, candle ms, ours ms
                                                             // The convolutions again with `--precision bf16` (AMX), where this CPU has it.
    let mut bf16_ms: Vec<Option<f64>> = Vec::new();
    // 3x3 stride-1 convolutions again by the per-tap GEMMs (Winograd switched off).
    let mut per_tap_ms: Vec<Option<f64>> = Vec::new();
    let amx = stereoflow::kernels::amx::available();

    // (name, cin, cout, h, w, k, padding, stride)
    let convs = [
        (
            "conv 7x7 s2 3->64 @576x960 (stem)",
            3,
            64,
            576,
            960,
            7,
            3,
            2,
        ),
        (
            "conv 3x3 64->64 @288x480 (layer1)",
            64,
            64,
            288,
            480,
            3,
            1,
            1,
        ),
        ("conv 3x3 96->96 @144x240", 96, 96, 144, 240, 3, 1, 1),
        (
            "conv 3x3 128->128 @144x240 (layer3)",
            128,
            128,
            144,
            240,
            3,
            1,
            1,
        ),
        (
            "conv 3x3 384->256 @144x240 (GRU z,r)",
            384,
            256,
            144,
            240,
            3,
            1,
            1,
        ),
        ("conv 1x1 256->256 @144x240", 256, 256, 144, 240, 1, 0, 1),
        ("conv 3x3 s2 128->128 @144x240", 128, 128, 144, 240, 3, 1, 2),
    ];
    for (name, cin, cout, h, w, k, p, s) in convs {
        let x = randn(&[1, cin, h, w]);
        let wt = randn(&[cout, cin, k, k]);
        let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let gflop = 2.0 * (cout * cin * k * k * ho * wo) as f64 / 1e9;
        let candle = median_ms(5, || drop(x.conv2d(&wt, p, s, 1, 1).unwrap()));
        // Weights made once into the layer's layouts, as the model's layers keep them.
        let cache = kernels::ConvCache::default();
        let conv = || drop(kernels::conv2d_with(&x, &wt, None, p, s, false, Some(&cache)).unwrap());
        let ours = median_ms(5, conv);
        rows.push((name.to_string(), gflop, candle, ours));
        per_tap_ms.push(((k, s) == (3, 1)).then(|| {
            kernels::set_winograd(false);
            let cache = kernels::ConvCache::default();
            let t = median_ms(5, || {
                drop(kernels::conv2d_with(&x, &wt, None, p, s, false, Some(&cache)).unwrap())
            });
            kernels::set_winograd(true);
            t
        }));
        bf16_ms.push(amx.then(|| {
            kernels::set_precision(kernels::Precision::Bf16).unwrap();
            let cache = kernels::ConvCache::default();
            let t = median_ms(5, || {
                drop(kernels::conv2d_with(&x, &wt, None, p, s, false, Some(&cache)).unwrap())
            });
            kernels::set_precision(kernels::Precision::F32).unwrap();
            t
        }));
    }
    // (name, cin, cout, h, w, k, padding, stride)
    let transposed = [
        (
            "conv_transpose 4x4 s4 384->48 @36x60 (DPT)",
            384,
            48,
            36,
            60,
            4,
            0,
            4,
        ),
        (
            "conv_transpose 4x4 s2 p1 48->32 @18x30x(24) (hourglass)",
            48,
            32,
            18 * 6,
            30 * 4,
            4,
            1,
            2,
        ),
    ];
    for (name, cin, cout, h, w, k, p, s) in transposed {
        let x = randn(&[1, cin, h, w]);
        let wt = randn(&[cin, cout, k, k]);
        let gflop = 2.0 * (cout * cin * k * k * h * w) as f64 / 1e9;
        let candle = median_ms(3, || drop(x.conv_transpose2d(&wt, p, 0, s, 1).unwrap()));
        let ours = median_ms(3, || {
            drop(kernels::conv_transpose2d(&x, &wt, None, p, s).unwrap())
        });
        rows.push((name.to_string(), gflop, candle, ours));
    }
    // (name, cin, cout, d, h, w, stride): the stage-1 hourglass at 960x540 (1/4: D 48).
    let conv3d = [
        (
            "conv3d 3x3x3 s2 16->32 @48x136x240 (hourglass down)",
            16,
            32,
            48,
            136,
            240,
            2,
        ),
        (
            "conv3d 3x3x3 32->32 @24x68x120 (hourglass)",
            32,
            32,
            24,
            68,
            120,
            1,
        ),
    ];
    for (name, cin, cout, d, h, w, s) in conv3d {
        let x = randn(&[1, cin, d, h, w]);
        let wt = randn(&[cout, cin, 3, 3, 3]);
        let out = |n: usize| (n + 2 - 3) / s + 1;
        let gflop = 2.0 * (cout * cin * 27 * out(d) * out(h) * out(w)) as f64 / 1e9;
        let conv = stereoflow::engine::layers::Conv3d::new(wt.clone(), None, s, 1).unwrap();
        // "candle" here: one conv2d per depth tap over every slice, the composed path Conv3d fuses.
        let candle = median_ms(3, || drop(per_tap_conv3d(&x, &wt, s, 1)));
        let ours = median_ms(3, || drop(conv.forward(&x).unwrap()));
        rows.push((name.to_string(), gflop, candle, ours));
    }
    {
        let (m, l, k) = (144 * 240, 240, 9);
        let v = randn(&[m, 1, l]);
        let x = (randn(&[m, k]) * 60.0)
            .unwrap()
            .broadcast_add(&Tensor::new(120f32, &Device::Cpu).unwrap())
            .unwrap();
        let candle = median_ms(5, || drop(kernels::sample1d_composed(&v, &x).unwrap()));
        let ours = median_ms(5, || drop(kernels::sample1d(&v, &x).unwrap()));
        rows.push((
            "sample1d 34560 x 240 at 9 taps (corr lookup)".into(),
            0.0,
            candle,
            ours,
        ));
    }
    // The StereoDiT pixel decoder's block, one call of 240 patches of 16 x 16 pixels, with
    // stereoflow-s's widths and stereoflow-cpu's; "candle" is its composition.
    for (name, hx, ratio) in [
        (
            "nerf block 240 x 256 px, hx 32, ratio 4 (StereoDiT decoder)",
            32,
            4,
        ),
        (
            "nerf block 240 x 256 px, hx 16, ratio 2 (stereoflow-cpu)",
            16,
            2,
        ),
    ] {
        let (patches, pixels) = (240, 256);
        let x = randn(&[patches, pixels, hx]);
        let params = randn(&[patches, 2 * hx * hx * ratio]);
        let g = randn(&[hx]);
        let gflop = 4.0 * (patches * pixels * hx * hx * ratio) as f64 / 1e9;
        let candle = median_ms(5, || {
            drop(
                stereoflow::kernels::fused::nerf_block_composed(&x, &params, &g, hx, ratio, 1e-6)
                    .unwrap(),
            )
        });
        let ours = median_ms(5, || {
            drop(stereoflow::kernels::fused::nerf_block(&x, &params, &g, hx, ratio, 1e-6).unwrap())
        });
        rows.push((name.to_string(), gflop, candle, ours));
    }
    let a = randn(&[2048, 2048]);
    let b = randn(&[2048, 2048]);
    let mm = median_ms(5, || drop(a.matmul(&b).unwrap()));
    let peak = 2.0 * 2048f64.powi(3) / 1e9 / (mm / 1e3);

    bf16_ms.resize(rows.len(), None);
    per_tap_ms.resize(rows.len(), None);
    if json {
        let items: Vec<String> = rows
            .iter()
            .zip(bf16_ms.iter().zip(&per_tap_ms))
            .map(|((n, g, c, o), (b, t))| {
                let b = b.map_or("null".to_string(), |b| format!("{b:.3}"));
                let t = t.map_or("null".to_string(), |t| format!("{t:.3}"));
                format!("{{\"op\": {n:?}, \"gflop\": {g}, \"candle_ms\": {c:.3}, \"ours_ms\": {o:.3}, \"per_tap_ms\": {t}, \"bf16_ms\": {b}}}")
            })
            .collect();
        println!(
            "{{\"threads\": {threads}, \"matmul_2048_gflops\": {peak:.1}, \"ops\": [{}]}}",
            items.join(", ")
        );
        return;
    }
    println!("{threads} thread(s); f32 matmul 2048^3: {mm:.1} ms = {peak:.0} GFLOP/s (the machine's measured peak)");
    println!(
        "{:<58} {:>10} {:>10} {:>9} {:>10} {:>10}",
        "op", "candle ms", "ours ms", "speed-up", "GFLOP/s", "bf16 ms"
    );
    for ((n, g, c, o), b) in rows.into_iter().zip(bf16_ms) {
        let rate = if g > 0.0 {
            format!(
                "{:.0} ({:.0}%)",
                g / (o / 1e3),
                100.0 * g / (o / 1e3) / peak
            )
        } else {
            "-".into()
        };
        let b = b.map_or("-".to_string(), |b| format!("{b:.2}"));
        println!(
            "{n:<58} {c:>10.2} {o:>10.2} {:>8.2}x {rate:>10} {b:>10}",
            c / o
        );
    }
}
