//! The memory guard: estimate a pair's peak memory before running it, and
//! refuse (with the figures and what to do) rather than be killed for it.
//!
//! The estimate adds the terms that dominate the engine's peak at padded size
//! Hp x Wp (P pixels), each from the loaded config:
//! - the process and the weights (a constant plus the stored bytes in f32, and the
//!   copies the convolutions keep in their kernels' layouts);
//! - activations linear in P (feature maps, volumes, GRU states), with a
//!   per-pixel cost proportional to the config's widths;
//! - the correlation pyramids, (Hp/s) (Wp/s)^2 floats over their pooled
//!   levels, which grow with P * Wp: stage 1's at 1/8, and stage 2's at 1/4
//!   only while it is stored (wide images compute it on the fly);
//! - one block of attention scores of a StereoDiT or the ViT (heads * N^2
//!   floats for N tokens, bounded by the block size the engine computes them in).
//!
//! Coefficients were fitted to peak RSS measured with `infer --timings`
//! (which prints both figures) on the built-in model and stereoflow-s;
//! tests/memory_guard.rs checks the estimate within 25% at three sizes.
//! Refit them when the engine's memory changes: examples/fit_memory.rs
//! measures the peaks and prints the fitted values.

use crate::engine::config::Config;
use anyhow::{bail, Result};

/// Fixed cost of the process: binary, thread stacks, allocator arenas. Measured: the
/// built-in model on a 96x64 pair peaks at 13.5 MB in a release build; the test profile's
/// binary (tests/memory_guard.rs in CI) takes about 6.7 MB more at 320x240, so the
/// constant sits between the two.
const BASE_BYTES: f64 = 20e6;
/// Measured bytes per byte of [`width_per_pixel`]'s count.
const LINEAR_COEF: f64 = 0.124;
/// Bytes held per byte of a stored stage-2 correlation pyramid (wide images compute
/// it on the fly instead: model::lookup::CORR_STORE_BYTES).
const CORR2_COPIES: f64 = 0.590;
/// Bytes held per byte of the stage-1 correlation pyramid (1/8 scale, always stored).
/// Fitted: larger than one copy, it also stands for stage 1's other costs that grow
/// with P * Wp.
const CORR1_COPIES: f64 = 4.205;
/// Bytes held per byte of one block of attention scores (model::ops::attention).
const ATTENTION_COPIES: f64 = 1.0;

/// Peak memory in bytes the engine needs for one pair at `padded` = (Hp, Wp);
/// `weight_bytes` is the parameters in f32, as the engine holds them.
///
/// [`COEFFICIENTS`] are fitted by examples/fit_memory.rs (relative least squares) on 9
/// runs at 2 threads (2-core AMD EPYC, Zen 1): the built-in model at 320x240, 741x500,
/// 1024x704, 1482x1000, 2000x1350 and 2964x1988, stereoflow-s (random weights) at 512x256,
/// 960x540 and 1482x1000. Every estimate is within 0.90-1.28 of the measured peak: above
/// 1.13 only at 320x240 (128 MB for 100 MB: the fixed part is the test profile's binary's),
/// below 0.92 at the built-in's 2000x1350 (688 MB for 761 MB) and stereoflow-s's 1482x1000
/// (1561 MB for 1698 MB); 1.59 GB for the built-in's 1.50 GB at 2964x1988.
pub fn estimate(cfg: &Config, weight_bytes: u64, padded: (usize, usize)) -> u64 {
    terms(cfg, weight_bytes, padded).total(COEFFICIENTS) as u64
}

/// The linear term's, the stored stage-2 pyramid's and the stage-1 pyramid's coefficients.
pub const COEFFICIENTS: [f64; 3] = [LINEAR_COEF, CORR2_COPIES, CORR1_COPIES];

/// The estimate of one pair before its coefficients: a fixed part (process, weights, one
/// block of attention scores) and the three parts the coefficients scale, in bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Terms {
    pub fixed: f64,
    /// Activations linear in the pixels, the stored stage-2 pyramid (0 when it is computed
    /// on the fly), the stage-1 pyramid.
    pub scaled: [f64; 3],
}

impl Terms {
    pub fn total(&self, coefficients: [f64; 3]) -> f64 {
        self.fixed
            + self
                .scaled
                .iter()
                .zip(coefficients)
                .map(|(t, c)| t * c)
                .sum::<f64>()
    }
}

/// The estimate's terms for one pair at `padded` = (Hp, Wp).
pub fn terms(cfg: &Config, weight_bytes: u64, padded: (usize, usize)) -> Terms {
    let (hp, wp) = (padded.0 as f64, padded.1 as f64);
    let p = hp * wp;
    let f32b = 4.0;
    let linear = width_per_pixel(cfg) * p;
    // A correlation pyramid at 1/s: (Hp/s) x (Wp/s) x (Wp/s) at level 0, halved along x' per level.
    let pyramid = |scale: f64, levels: usize| -> f64 {
        let sum: f64 = (0..levels.max(1)).map(|l| 0.5f64.powi(l as i32)).sum();
        (hp / scale) * (wp / scale) * (wp / scale) * sum * f32b
    };
    let stored2 = (hp / 4.0) * (wp / 4.0) * (wp / 4.0) * f32b * 1.5
        <= crate::engine::lookup::CORR_STORE_BYTES as f64;
    let corr2 = if stored2 {
        pyramid(4.0, cfg.stage2.corr_levels)
    } else {
        0.0
    };
    let corr1 = pyramid(8.0, cfg.stage1.corr_levels);
    let dit_tokens = p / (cfg.dit.patch_size * cfg.dit.patch_size) as f64;
    let dit_attention = cfg.dit.num_heads as f64 * dit_tokens * dit_tokens * f32b;
    let vit_attention = cfg.depth_model.as_ref().map_or(0.0, |d| {
        let tokens = p / 256.0 + 1.0; // the token grid is (Hp/16) x (Wp/16), plus the class token
        d.num_heads as f64 * tokens * tokens * f32b
    });
    // Scores are computed a block of query rows at a time (model::ops::attention's block
    // off the CPU; the CPU kernels hold less, a few MB per thread).
    let block = crate::engine::ops::ATTENTION_BLOCK_BYTES as f64;
    let attention = ATTENTION_COPIES * dit_attention.max(vit_attention).min(block);
    // The binary's allocator may hold up to KEPT_FLOOR of freed blocks at any size (more on
    // large pairs, within the fitted coefficients' share).
    let fixed =
        BASE_BYTES + crate::kernels::alloc::KEPT_FLOOR as f64 + weight_bytes as f64 + attention;
    Terms {
        fixed,
        scaled: [linear, corr2, corr1],
    }
}

/// Coefficients minimising the squared relative error of [`Terms::total`] against the
/// measured peaks (bytes). A term no sample has keeps its coefficient from `fallback`.
pub fn fit(samples: &[(Terms, f64)], fallback: [f64; 3]) -> [f64; 3] {
    // Normal equations of rows s_i / m_i against targets (m_i - fixed_i) / m_i, over the
    // terms some sample has.
    let used: Vec<usize> = (0..3)
        .filter(|&k| samples.iter().any(|(t, _)| t.scaled[k] > 0.0))
        .collect();
    let n = used.len();
    let mut a = vec![vec![0f64; n + 1]; n];
    for (t, m) in samples {
        let row: Vec<f64> = used.iter().map(|&k| t.scaled[k] / m).collect();
        let target = (m - t.fixed) / m;
        for i in 0..n {
            for j in 0..n {
                a[i][j] += row[i] * row[j];
            }
            a[i][n] += row[i] * target;
        }
    }
    // Gaussian elimination with partial pivoting; a singular system keeps the fallback.
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))
            .unwrap_or(col);
        a.swap(col, pivot);
        if a[col][col].abs() < 1e-12 {
            return fallback;
        }
        for r in 0..n {
            if r != col {
                let f = a[r][col] / a[col][col];
                for c in col..=n {
                    a[r][c] -= f * a[col][c];
                }
            }
        }
    }
    let mut out = fallback;
    for (i, &k) in used.iter().enumerate() {
        out[k] = a[i][n] / a[i][i];
    }
    out
}

/// Bytes per padded pixel of the activations that scale with the image: the
/// widest maps at full, 1/2, 1/4 and 1/8 scale and the stage-1 volume.
fn width_per_pixel(cfg: &Config) -> f64 {
    let f32b = 4.0;
    let e = &cfg.encoder;
    let full = (e.stem_dim * 3 + 16 + cfg.dit.dec_hidden * 3) as f64; // stems, full-size disparity maps, pixel decoder
    let half = (e.layer_dims[0] + e.layer_dims[1]) as f64 * 3.0 / 4.0;
    let quarter = (e.layer_dims[2] + e.fnet_dim * 2 + cfg.hidden_dims.iter().sum::<usize>() * 3)
        as f64
        / 16.0;
    let s1 = &cfg.stage1;
    let candidates = (cfg.max_disp / s1.scale) as f64;
    let volume = (s1.groups + s1.concat_dim + s1.hourglass_dims[0] * 3) as f64 * candidates / 64.0;
    // The ViT's tokens and the DPT's maps (fitted: 8 live copies).
    let dpt = cfg.depth_model.as_ref().map_or(0.0, |d| {
        8.0 * ((d.dpt_features * 4) as f64 / 16.0 + d.embed_dim as f64 * 8.0 / 256.0)
    });
    (full + half + quarter + volume + dpt) * f32b
}

/// Memory available to this process: MemAvailable, bounded by a cgroup limit if there is one.
pub fn available() -> Option<u64> {
    let mut avail = proc_kb_field("/proc/meminfo", "MemAvailable:")?;
    let cgroup = |name: &str| {
        std::fs::read_to_string(name)
            .ok()
            .and_then(|t| t.trim().parse::<u64>().ok())
    };
    if let (Some(max), current) = (
        cgroup("/sys/fs/cgroup/memory.max"),
        cgroup("/sys/fs/cgroup/memory.current"),
    ) {
        avail = avail.min(max.saturating_sub(current.unwrap_or(0)));
    }
    Some(avail)
}

/// Peak resident memory of this process so far (VmHWM), in bytes.
pub fn peak_rss() -> Option<u64> {
    proc_kb_field("/proc/self/status", "VmHWM:")
}

/// The `KEY:   N kB` line of a /proc file, in bytes.
fn proc_kb_field(file: &str, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(file).ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map(|kb| kb * 1024)
}

/// Parses `--max-memory`: bytes with an optional K, M, G or T suffix (powers of 1024), e.g. 8G.
/// Largest --max-memory accepted.
const MAX_BUDGET: u64 = 1 << 50;

pub fn parse_size(s: &str) -> Result<u64> {
    let t = s.trim();
    let (num, mult) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let m = match c.to_ascii_uppercase() {
                'K' => 1u64 << 10,
                'M' => 1 << 20,
                'G' => 1 << 30,
                'T' => 1 << 40,
                'B' => 1,
                _ => bail!("--max-memory {s:?}: expected a size such as 8G, 512M or 1000000"),
            };
            (&t[..i], m)
        }
        _ => (t, 1),
    };
    let v: f64 = num.trim().parse().map_err(|_| {
        anyhow::anyhow!("--max-memory {s:?}: expected a size such as 8G, 512M or 1000000")
    })?;
    if !(v.is_finite() && v > 0.0) {
        bail!("--max-memory {s:?}: must be positive");
    }
    // Beyond any machine: a typo, which must not switch the guard off unnoticed.
    if v * mult as f64 > MAX_BUDGET as f64 {
        bail!(
            "--max-memory {s:?}: more than {} TiB, beyond any machine",
            MAX_BUDGET >> 40
        );
    }
    Ok((v * mult as f64) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("8G").unwrap(), 8 << 30);
        assert_eq!(parse_size("512m").unwrap(), 512 << 20);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        assert_eq!(parse_size("1.5K").unwrap(), 1536);
        for bad in ["", "G", "-1G", "8X", "nan"] {
            assert!(parse_size(bad).is_err(), "{bad:?} accepted");
        }
    }

    /// Peaks made from known coefficients are fitted back to them; a term no sample has
    /// keeps the fallback.
    #[test]
    fn fit_recovers_known_coefficients() {
        let truth = [0.6, 1.2, 3.5];
        let t = |fixed: f64, a: f64, b: f64, c: f64| Terms {
            fixed,
            scaled: [a, b, c],
        };
        let terms = [
            t(5e7, 1e8, 2e7, 1e6),
            t(5e7, 4e8, 0.0, 8e6),
            t(6e7, 9e8, 1e8, 2.7e7),
            t(4e7, 2e9, 0.0, 1e8),
        ];
        let samples: Vec<(Terms, f64)> = terms.iter().map(|t| (*t, t.total(truth))).collect();
        let got = fit(&samples, [9.0; 3]);
        for (g, w) in got.iter().zip(truth) {
            assert!((g - w).abs() < 1e-9, "{got:?}");
        }
        let no_corr2: Vec<(Terms, f64)> = samples
            .iter()
            .map(|(t, m)| {
                (
                    Terms {
                        scaled: [t.scaled[0], 0.0, t.scaled[2]],
                        ..*t
                    },
                    *m,
                )
            })
            .collect();
        assert_eq!(fit(&no_corr2, [9.0; 3])[1], 9.0);
    }
}
