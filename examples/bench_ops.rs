//! Per-operation timings of the engine's own CPU kernels against candle's ops
//! on the main shapes of stereoflow-s at 960x540, plus the f32 matmul peak.
//! `scripts/bench_ops.py` runs this beside PyTorch on the same shapes.
//!
//!   cargo run --release --example bench_ops -- [--threads N] [--json]
//!
//! Each op runs once to warm up, then `reps` times; the median is reported.

use candle_core::{Device, Tensor};
use std::time::Instant;
use stereoflow::model::{kernels, ops};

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

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let threads = args.iter().position(|a| a == "--threads").and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(2usize);
    let json = args.iter().any(|a| a == "--json");
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().unwrap();
    let mut rows: Vec<(String, f64, f64, f64)> = Vec::new(); // name, gflop, candle ms, ours ms

    // (name, cin, cout, h, w, k, padding, stride)
    let convs = [
        ("conv 7x7 s2 3->64 @576x960 (stem)", 3, 64, 576, 960, 7, 3, 2),
        ("conv 3x3 64->64 @288x480 (layer1)", 64, 64, 288, 480, 3, 1, 1),
        ("conv 3x3 96->96 @144x240", 96, 96, 144, 240, 3, 1, 1),
        ("conv 3x3 128->128 @144x240 (layer3)", 128, 128, 144, 240, 3, 1, 1),
        ("conv 3x3 384->256 @144x240 (GRU z,r)", 384, 256, 144, 240, 3, 1, 1),
        ("conv 1x1 256->256 @144x240", 256, 256, 144, 240, 1, 0, 1),
        ("conv 3x3 s2 128->128 @144x240", 128, 128, 144, 240, 3, 1, 2),
    ];
    for (name, cin, cout, h, w, k, p, s) in convs {
        let x = randn(&[1, cin, h, w]);
        let wt = randn(&[cout, cin, k, k]);
        let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let gflop = 2.0 * (cout * cin * k * k * ho * wo) as f64 / 1e9;
        let candle = median_ms(5, || drop(x.conv2d(&wt, p, s, 1, 1).unwrap()));
        let ours = median_ms(5, || drop(kernels::conv2d(&x, &wt, None, p, s).unwrap()));
        rows.push((name.to_string(), gflop, candle, ours));
    }
    // (name, cin, cout, h, w, k, padding, stride)
    let transposed = [("conv_transpose 4x4 s4 384->48 @36x60 (DPT)", 384, 48, 36, 60, 4, 0, 4), ("conv_transpose 4x4 s2 p1 48->32 @18x30x(24) (hourglass)", 48, 32, 18 * 6, 30 * 4, 4, 1, 2)];
    for (name, cin, cout, h, w, k, p, s) in transposed {
        let x = randn(&[1, cin, h, w]);
        let wt = randn(&[cin, cout, k, k]);
        let gflop = 2.0 * (cout * cin * k * k * h * w) as f64 / 1e9;
        let candle = median_ms(3, || drop(x.conv_transpose2d(&wt, p, 0, s, 1).unwrap()));
        let ours = median_ms(3, || drop(kernels::conv_transpose2d(&x, &wt, None, p, s).unwrap()));
        rows.push((name.to_string(), gflop, candle, ours));
    }
    {
        let (m, l, k) = (144 * 240, 240, 9);
        let v = randn(&[m, 1, l]);
        let x = (randn(&[m, k]) * 60.0).unwrap().broadcast_add(&Tensor::new(120f32, &Device::Cpu).unwrap()).unwrap();
        let candle = median_ms(5, || drop(ops::sample1d(&v, &x).unwrap()));
        let ours = median_ms(5, || drop(kernels::sample1d(&v, &x).unwrap()));
        rows.push(("sample1d 34560 x 240 at 9 taps (corr lookup)".into(), 0.0, candle, ours));
    }
    let a = randn(&[2048, 2048]);
    let b = randn(&[2048, 2048]);
    let mm = median_ms(5, || drop(a.matmul(&b).unwrap()));
    let peak = 2.0 * 2048f64.powi(3) / 1e9 / (mm / 1e3);

    if json {
        let items: Vec<String> = rows
            .iter()
            .map(|(n, g, c, o)| format!("{{\"op\": {n:?}, \"gflop\": {g}, \"candle_ms\": {c:.3}, \"ours_ms\": {o:.3}}}"))
            .collect();
        println!("{{\"threads\": {threads}, \"matmul_2048_gflops\": {peak:.1}, \"ops\": [{}]}}", items.join(", "));
        return;
    }
    println!("{threads} thread(s); f32 matmul 2048^3: {mm:.1} ms = {peak:.0} GFLOP/s (the machine's measured peak)");
    println!("{:<58} {:>10} {:>10} {:>9} {:>10}", "op", "candle ms", "ours ms", "speed-up", "GFLOP/s");
    for (n, g, c, o) in rows {
        let rate = if g > 0.0 { format!("{:.0} ({:.0}%)", g / (o / 1e3), 100.0 * g / (o / 1e3) / peak) } else { "-".into() };
        println!("{n:<58} {c:>10.2} {o:>10.2} {:>8.2}x {rate:>10}", c / o);
    }
}
