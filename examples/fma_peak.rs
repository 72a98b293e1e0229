//! This CPU's f32 fused multiply-add peak: every thread runs independent FMA chains on
//! registers (no memory traffic), on the widest vectors the CPU has (AVX-512, else AVX2).
//! A convolution or matrix product can approach this figure, never pass it (counted at
//! its own FLOPs; Winograd's saved products can make a convolution look faster).
//!
//!   cargo run --release --example fma_peak -- [THREADS,...] [SECONDS]
//!
//! Prints one line per thread count: `threads N: G GFLOP/s (vector width, chains)`, the best
//! of 5 timed rounds of SECONDS/5 each (default 2 s in all), so a frequency dip or a
//! neighbour's burst does not lower the figure.

use std::time::Instant;

/// Independent accumulators per thread: enough to cover the FMA latency (4-5 cycles) on
/// two pipes, so the chains never wait on each other.
const CHAINS: usize = 12;

/// FMAs per lane of one call: `rounds` x CHAINS.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2(rounds: u64) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(0.0); CHAINS];
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    for _ in 0..rounds {
        for x in acc.iter_mut() {
            *x = _mm256_fmadd_ps(*x, a, b);
        }
    }
    let mut sum = _mm256_setzero_ps();
    for x in acc {
        sum = _mm256_add_ps(sum, x);
    }
    let mut out = [0f32; 8];
    // SAFETY: `out` holds 8 f32, the store is unaligned.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
    out.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn run_avx512(rounds: u64) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(0.0); CHAINS];
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    for _ in 0..rounds {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, a, b);
        }
    }
    let mut sum = _mm512_setzero_ps();
    for x in acc {
        sum = _mm512_add_ps(sum, x);
    }
    _mm512_reduce_add_ps(sum)
}

/// One FMA loop: f32 lanes per vector, the instruction set's name, `rounds` -> a sum to keep.
struct Kernel {
    lanes: usize,
    name: &'static str,
    run: fn(u64) -> f32,
}

/// The widest FMA this CPU has.
fn kernel() -> Option<Kernel> {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            return Some(Kernel {
                lanes: 16,
                name: "AVX-512",
                // SAFETY: the feature was detected at run time.
                run: |n| unsafe { run_avx512(n) },
            });
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Some(Kernel {
                lanes: 8,
                name: "AVX2",
                // SAFETY: the features were detected at run time.
                run: |n| unsafe { run_avx2(n) },
            });
        }
    }
    None
}

/// GFLOP/s of `threads` threads each running `rounds` rounds at once.
fn measure(threads: usize, rounds: u64, lanes: usize, f: fn(u64) -> f32) -> f64 {
    let start = Instant::now();
    let sink: f32 = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads).map(|_| s.spawn(move || f(rounds))).collect();
        handles.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
    });
    let secs = start.elapsed().as_secs_f64();
    std::hint::black_box(sink);
    let flops = 2.0 * (threads * lanes * CHAINS) as f64 * rounds as f64;
    flops / secs / 1e9
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let counts: Vec<usize> = match args.first() {
        Some(list) => list
            .split(',')
            .map(|t| t.parse().unwrap_or(1).max(1))
            .collect(),
        None => (1..=cores).collect(),
    };
    let seconds: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2.0);
    let Some(Kernel {
        lanes,
        name,
        run: f,
    }) = kernel()
    else {
        eprintln!("fma_peak: this CPU has neither AVX2+FMA nor AVX-512; nothing to measure");
        std::process::exit(1);
    };
    for threads in counts {
        // Size a round so one takes about seconds / 5.
        let probe = 1u64 << 20;
        let rate = measure(threads, probe, lanes, f); // GFLOP/s, also a warm-up
        let per_round = 2.0 * (threads * lanes * CHAINS) as f64 / 1e9 / rate;
        let rounds = ((seconds / 5.0 / per_round) as u64).max(probe);
        let best = (0..5)
            .map(|_| measure(threads, rounds, lanes, f))
            .fold(0f64, f64::max);
        println!(
            "threads {threads}: {best:.1} GFLOP/s ({name}, {lanes} f32 lanes, {CHAINS} chains)"
        );
    }
}
