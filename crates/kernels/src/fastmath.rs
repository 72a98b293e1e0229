//! Branch-free f32 exp, tanh, sigmoid and erf for the fused kernels: plain
//! arithmetic and bit operations, so loops over them vectorize (libm's expf
//! is a call per value: 5-8 % of the engine's time in softmax, GELU, SiLU and
//! the GRU gates before). Errors against f64, tested below over dense sweeps:
//! exp within 2e-7 relative, tanh and sigmoid within 3e-7 absolute, erf within
//! 5e-7 absolute.

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in two so that n * LN2_HI is exact for the n that occur.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const ROUNDER: f32 = 12_582_912.0;

/// e^x: x = n ln2 + r with |r| <= ln2 / 2, e^r by its degree-7 Taylor
/// polynomial, 2^n put into the exponent bits. Saturates below -87.3 (to
/// about 1e-38) and above 88.3 (to about 2e38); NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    // Round to nearest by the 1.5 * 2^23 trick: plain adds, where floor() is a libm call
    // without SSE4.1 (the baseline x86-64 target).
    let shifted = x * LOG2E + ROUNDER;
    let n = shifted - ROUNDER;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2^n from the integer n held in the low mantissa bits of `shifted` (its bits are those of
    // ROUNDER plus n): integer arithmetic that vectorizes, where `n as i32` (a saturating cast)
    // compiles to one scalar conversion per lane.
    let biased = shifted
        .to_bits()
        .wrapping_sub(ROUNDER.to_bits())
        .wrapping_add(127);
    p * f32::from_bits(biased << 23)
}

/// 1 / (1 + e^-x).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 1 - 2 / (e^2x + 1); near zero by its odd Taylor polynomial,
/// where the difference would cancel.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let far = 1.0 - 2.0 / (exp(2.0 * x) + 1.0);
    let x2 = x * x;
    let near = x * (1.0 + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0))));
    if x.abs() < 0.125 {
        near
    } else {
        far
    }
}

/// x sigmoid(x).
#[inline(always)]
pub fn silu(x: f32) -> f32 {
    x * sigmoid(x)
}

/// [`exp`] of eight lanes with FMA: the same reduction, polynomial and exponent bits, each
/// multiply-add fused (plain Rust may not fuse them), so within exp's bounds and rounded
/// slightly differently.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn exp_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    // max(lo, x) then min(hi, .): each returns its second operand when one is NaN.
    let x = _mm256_min_ps(
        _mm256_set1_ps(88.3),
        _mm256_max_ps(_mm256_set1_ps(-87.3), x),
    );
    let shifted = _mm256_fmadd_ps(x, _mm256_set1_ps(LOG2E), _mm256_set1_ps(ROUNDER));
    let n = _mm256_sub_ps(shifted, _mm256_set1_ps(ROUNDER));
    let r = _mm256_fnmadd_ps(
        n,
        _mm256_set1_ps(LN2_LO),
        _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x),
    );
    let mut p = _mm256_set1_ps(1.0 / 5040.0);
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let biased = _mm256_add_epi32(
        _mm256_sub_epi32(
            _mm256_castps_si256(shifted),
            _mm256_set1_epi32(ROUNDER.to_bits() as i32),
        ),
        _mm256_set1_epi32(127),
    );
    _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32(biased, 23)))
}

/// [`silu`] of eight lanes, x / (1 + e^-x) with [`exp_avx2`].
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn silu_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let e = exp_avx2(_mm256_sub_ps(_mm256_setzero_ps(), x));
    _mm256_div_ps(x, _mm256_add_ps(_mm256_set1_ps(1.0), e))
}

/// erf by Abramowitz and Stegun 7.1.26 (|error| < 1.5e-7), odd extension;
/// below 0.5 by its Taylor series, where 7.1.26's difference would cancel.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let far = 1.0 - poly * exp(-a * a);
    let a2 = a * a;
    let near = std::f32::consts::FRAC_2_SQRT_PI
        * a
        * (1.0
            + a2 * (-1.0 / 3.0
                + a2 * (0.1 + a2 * (-1.0 / 42.0 + a2 * (1.0 / 216.0 + a2 * (-1.0 / 1320.0))))));
    (if a < 0.5 { near } else { far }).copysign(x)
}

/// GELU with the exact (erf) form, as torch's default.
#[inline(always)]
pub fn gelu_erf(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// Defines `$name(dst, inputs..., f)`: dst[i] = f(inputs[i]...), the loop compiled for
/// AVX-512 or AVX2+FMA when this CPU has them ([`vectorized`]; the binary itself targets
/// baseline x86-64), so the inlined fastmath vectorizes 16 or 8 wide.
macro_rules! multiversioned_map {
    ($name:ident, $($input:ident),+) => {
        #[allow(clippy::too_many_arguments)]
        pub fn $name(dst: &mut [f32], $($input: &[f32],)+ f: impl Fn($(multiversioned_map!(@f32 $input)),+) -> f32 + Copy) {
            vectorized(#[inline(always)] || {
                let n = dst.len();
                $(let $input = &$input[..n];)+
                for i in 0..n {
                    dst[i] = f($($input[i]),+);
                }
            })
        }
    };
    (@f32 $input:ident) => { f32 };
}

/// Which hand-written vector loops a kernel runs: the widest this CPU has (the tests run
/// each one it has against the others).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Portable,
}

impl Isa {
    pub fn available() -> Vec<Isa> {
        let mut isas = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            // The AVX-512 kernels' callers also run AVX2+FMA code (exp_avx2, the AVX2 tiles):
            // a VM that shows avx512f but masks avx2 or fma gets the portable loops.
            let avx2 =
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            if avx2 && std::is_x86_feature_detected!("avx512f") {
                isas.push(Isa::Avx512);
            }
            if avx2 {
                isas.push(Isa::Avx2);
            }
        }
        isas.push(Isa::Portable);
        isas
    }

    pub fn best() -> Isa {
        static BEST: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| Isa::available()[0])
    }
}

/// The L2 cache one core has, in bytes, as Linux reports it (sysfs: the cache's size over
/// the CPUs that share it); 2 MB where it does not (the Xeon the kernels' blocks were first
/// sized on). Zen 3 has 512 KB, where blocks sized for 2 MB spill to the shared L3.
pub fn l2_cache_bytes() -> usize {
    static BYTES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *BYTES.get_or_init(|| {
        l2_per_core(std::path::Path::new("/sys/devices/system/cpu/cpu0/cache")).unwrap_or(2 << 20)
    })
}

/// The data or unified level-2 cache among `cache`'s index* folders, over the CPUs sharing it.
fn l2_per_core(cache: &std::path::Path) -> Option<usize> {
    (0..16).find_map(|i| {
        let dir = cache.join(format!("index{i}"));
        let read = |name: &str| std::fs::read_to_string(dir.join(name)).ok();
        if read("level")?.trim() != "2" || read("type")?.trim() == "Instruction" {
            return None;
        }
        let sharing = read("shared_cpu_list")
            .and_then(|l| count_cpus(&l))
            .unwrap_or(1);
        Some(parse_cache_size(&read("size")?)? / sharing)
    })
}

/// CPUs in a sysfs CPU list ("0", "0-3,8,10-11"); None when malformed or empty.
fn count_cpus(list: &str) -> Option<usize> {
    let mut n = 0usize;
    for part in list.trim().split(',') {
        let (lo, hi) = part.split_once('-').unwrap_or((part, part));
        let (lo, hi): (usize, usize) = (lo.parse().ok()?, hi.parse().ok()?);
        n += hi.checked_sub(lo)? + 1;
    }
    (n > 0).then_some(n)
}

/// A sysfs cache size ("512K", "2048K", "1M", "32768"), in bytes.
fn parse_cache_size(text: &str) -> Option<usize> {
    let text = text.trim();
    let (digits, unit) = match text.char_indices().find(|(_, c)| !c.is_ascii_digit()) {
        Some((at, _)) => text.split_at(at),
        None => (text, ""),
    };
    let unit = match unit {
        "" => 1,
        "K" => 1 << 10,
        "M" => 1 << 20,
        _ => return None,
    };
    digits
        .parse::<usize>()
        .ok()
        .filter(|&n| n > 0)?
        .checked_mul(unit)
}

/// The first n floats from p as one AVX vector (all 8 when n >= 8), zero past them; only
/// those n addresses are read. AVX2's masked load (VMASKMOVPS) is not promised by AMD's
/// manual to leave masked-off lanes unread (page faults are "implementation dependent"),
/// so a partial vector at a row's end goes through the stack instead (few: one per row or
/// run).
///
/// # Safety
/// The CPU has AVX; p .. p + min(n, 8) are readable floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
pub unsafe fn load_first8(p: *const f32, n: usize) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::_mm256_loadu_ps;
    if n >= 8 {
        // SAFETY: the caller's contract (8 readable floats).
        return unsafe { _mm256_loadu_ps(p) };
    }
    let mut lanes = [0f32; 8];
    // SAFETY: the caller's contract (n readable floats); `lanes` holds 8.
    unsafe {
        std::ptr::copy_nonoverlapping(p, lanes.as_mut_ptr(), n);
        _mm256_loadu_ps(lanes.as_ptr())
    }
}

/// Writes the first n lanes of v to p (all 8 when n >= 8); the other addresses are not
/// touched ([`load_first8`]'s counterpart).
///
/// # Safety
/// The CPU has AVX; p .. p + min(n, 8) are writable floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
pub unsafe fn store_first8(p: *mut f32, n: usize, v: std::arch::x86_64::__m256) {
    use std::arch::x86_64::_mm256_storeu_ps;
    // SAFETY: the caller's contract for p; `lanes` holds 8 floats.
    unsafe {
        if n >= 8 {
            return _mm256_storeu_ps(p, v);
        }
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), v);
        std::ptr::copy_nonoverlapping(lanes.as_ptr(), p, n);
    }
}

/// Runs f in a frame compiled for AVX-512 (or AVX2+FMA) when this CPU has it: the loops
/// that f's body inlines (the maps below, a kernel's per-task work) vectorize at that width
/// instead of the baseline's SSE2. f must be an `#[inline(always)]` closure: a closure
/// LLVM leaves out of line stays baseline code.
#[inline(always)]
pub fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        unsafe fn wide<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        match Isa::best() {
            // SAFETY: the CPU has AVX-512F (Isa::available checked it).
            Isa::Avx512 => return unsafe { wide(f) },
            // SAFETY: the CPU has AVX2 and FMA (Isa::available checked them).
            Isa::Avx2 => return unsafe { avx2(f) },
            Isa::Portable => {}
        }
    }
    f()
}

/// `n` floats made in parallel like [`par_filled`], but not zeroed first: for the copies
/// (permutes, padding, stacking), which write every value once, zeroing doubled the writes.
///
/// # Safety
/// `f(i, chunk)` must initialise every element of its chunk (the buffer is returned as
/// initialised floats).
pub unsafe fn par_written(
    n: usize,
    chunk: usize,
    f: impl Fn(usize, &mut [std::mem::MaybeUninit<f32>]) + Sync + Send,
) -> Vec<f32> {
    use rayon::prelude::*;
    let mut out: Vec<f32> = Vec::with_capacity(n);
    out.spare_capacity_mut()[..n]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(i, dst)| f(i, dst));
    // SAFETY: the chunks cover 0..n, and the caller's f initialised each of them.
    unsafe { out.set_len(n) };
    out
}

/// Copies `src` into `dst` (equal lengths), initialising it.
pub fn write_slice(dst: &mut [std::mem::MaybeUninit<f32>], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "write_slice: lengths differ");
    // SAFETY: both hold dst.len() floats; MaybeUninit<f32> has f32's layout; a fresh
    // output never overlaps its input.
    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr() as *mut f32, src.len()) };
}

/// Sets every element of `dst` to `v`.
pub fn write_fill(dst: &mut [std::mem::MaybeUninit<f32>], v: f32) {
    for d in dst {
        d.write(v);
    }
}

/// `n` floats made in parallel, `f(i, chunk)` writing chunk i (`chunk` floats, the last
/// one fewer), each chunk zeroed by the task that then fills it. `vec![0.0; n]` first
/// zeroes (and faults in) the whole buffer on the calling thread while the others wait:
/// about a third of the serial time of stereoflow-s's stage 2 on 2 threads.
pub fn par_filled(n: usize, chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) -> Vec<f32> {
    // SAFETY: each chunk is zeroed before f sees it, so every element is initialised.
    unsafe {
        par_written(n, chunk, |i, dst| {
            write_fill(dst, 0.0);
            // SAFETY: every element of dst was just initialised; MaybeUninit<f32> has f32's layout.
            let dst = &mut *(dst as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]);
            f(i, dst);
        })
    }
}

multiversioned_map!(map1, a);
multiversioned_map!(map2, a, b);
multiversioned_map!(map3, a, b, c);
multiversioned_map!(map4, a, b, c, d);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_sizes_parse_as_sysfs_writes_them() {
        assert_eq!(parse_cache_size("512K\n"), Some(512 << 10));
        assert_eq!(parse_cache_size("2048K"), Some(2 << 20));
        assert_eq!(parse_cache_size("1M"), Some(1 << 20));
        assert_eq!(parse_cache_size("32768"), Some(32768));
        for bad in ["", "K", "0K", "12Q", "-1K", "1.5M"] {
            assert_eq!(parse_cache_size(bad), None, "{bad:?}");
        }
        assert_eq!(parse_cache_size("99999999999999999999K"), None);
        assert_eq!(count_cpus("0\n"), Some(1));
        assert_eq!(count_cpus("0-3,8,10-11"), Some(7));
        for bad in ["", "3-1", "a", "0,,1"] {
            assert_eq!(count_cpus(bad), None, "{bad:?}");
        }
    }

    /// The L2 entry is found among the cache folders and divided by the CPUs sharing it;
    /// instruction caches, other levels and unreadable entries are passed over.
    #[test]
    fn l2_is_read_from_the_cache_folders() {
        let root = tempfile::tempdir().unwrap();
        let entry = |i: usize, level: &str, kind: &str, size: &str, shared: Option<&str>| {
            let d = root.path().join(format!("index{i}"));
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("level"), level).unwrap();
            std::fs::write(d.join("type"), kind).unwrap();
            std::fs::write(d.join("size"), size).unwrap();
            if let Some(s) = shared {
                std::fs::write(d.join("shared_cpu_list"), s).unwrap();
            }
        };
        assert_eq!(l2_per_core(root.path()), None);
        entry(0, "1\n", "Data\n", "32K\n", Some("0\n"));
        entry(1, "1\n", "Instruction\n", "32K\n", Some("0\n"));
        assert_eq!(l2_per_core(root.path()), None);
        entry(2, "2\n", "Unified\n", "2048K\n", Some("0-3\n"));
        assert_eq!(l2_per_core(root.path()), Some(512 << 10));
        entry(2, "2\n", "Unified\n", "512K\n", None);
        std::fs::remove_file(root.path().join("index2/shared_cpu_list")).unwrap();
        assert_eq!(l2_per_core(root.path()), Some(512 << 10));
    }

    fn sweep(lo: f32, hi: f32, n: usize) -> impl Iterator<Item = f32> {
        (0..=n).map(move |i| lo + (hi - lo) * i as f32 / n as f32)
    }

    /// The AVX2 exp and silu against f64 within the scalar functions' bounds, over the same
    /// sweeps, plus saturation and NaN.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_exp_and_silu_are_close_to_f64() {
        if !Isa::available().contains(&Isa::Avx2) {
            return;
        }
        use std::arch::x86_64::*;
        let lanes = |f: unsafe fn(__m256) -> __m256, xs: &[f32]| -> Vec<f32> {
            xs.chunks(8)
                .flat_map(|c| {
                    let mut v = [0f32; 8];
                    v[..c.len()].copy_from_slice(c);
                    // SAFETY: the CPU has AVX2 and FMA (checked above); v holds 8 values.
                    unsafe { _mm256_storeu_ps(v.as_mut_ptr(), f(_mm256_loadu_ps(v.as_ptr()))) };
                    v.into_iter().take(c.len())
                })
                .collect()
        };
        let xs: Vec<f32> = sweep(-87.0, 88.0, 400_000).collect();
        for (&x, y) in xs.iter().zip(lanes(exp_avx2, &xs)) {
            let want = (x as f64).exp();
            assert!(
                ((y as f64 - want) / want).abs() < 2e-7,
                "exp({x}): {y} vs {want}"
            );
        }
        let xs: Vec<f32> = sweep(-30.0, 30.0, 600_001).collect();
        for (&x, y) in xs.iter().zip(lanes(silu_avx2, &xs)) {
            let xd = x as f64;
            let want = xd / (1.0 + (-xd).exp());
            assert!(
                (y as f64 - want).abs() < 3e-7 * (1.0 + xd.abs()),
                "silu({x}): {y} vs {want}"
            );
        }
        let edge = lanes(exp_avx2, &[-1000.0, 1000.0, f32::NAN, 0.0]);
        assert!(
            edge[0] < 1e-37
                && edge[0] >= 0.0
                && edge[1] > 1e38
                && edge[1].is_finite()
                && edge[2].is_nan()
                && edge[3] == 1.0,
            "{edge:?}"
        );
        let edge = lanes(silu_avx2, &[-1000.0, 1000.0, f32::NAN]);
        assert!(
            edge[0].abs() < 1e-30 && edge[1] == 1000.0 && edge[2].is_nan(),
            "{edge:?}"
        );
    }

    #[test]
    fn exp_is_within_2e_7_relative() {
        for x in sweep(-87.0, 88.0, 400_000) {
            let want = (x as f64).exp();
            let rel = ((exp(x) as f64 - want) / want).abs();
            assert!(rel < 2e-7, "exp({x}): {} vs {want} (rel {rel})", exp(x));
        }
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) < 1e-37 && exp(-1000.0) >= 0.0);
        assert!(exp(1000.0) > 1e38 && exp(1000.0).is_finite());
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn sigmoid_tanh_silu_gelu_erf_are_close_to_f64() {
        for x in sweep(-30.0, 30.0, 600_001) {
            let xd = x as f64;
            let checks = [
                (
                    "sigmoid",
                    sigmoid(x) as f64,
                    1.0 / (1.0 + (-xd).exp()),
                    3e-7,
                ),
                ("tanh", tanh(x) as f64, xd.tanh(), 3e-7),
                ("erf", erf(x) as f64, erf_f64(xd), 5e-7),
                // SiLU and GELU scale those errors by |x|.
                (
                    "silu",
                    silu(x) as f64,
                    xd / (1.0 + (-xd).exp()),
                    3e-7 * (1.0 + xd.abs()),
                ),
                (
                    "gelu",
                    gelu_erf(x) as f64,
                    0.5 * xd * (1.0 + erf_f64(xd / 2f64.sqrt())),
                    5e-7 * (1.0 + xd.abs()),
                ),
            ];
            for (name, got, want, tol) in checks {
                assert!((got - want).abs() <= tol, "{name}({x}): {got} vs {want}");
            }
        }
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(erf(0.0), 0.0);
    }

    /// erf in f64 by its Taylor series (|x| < 3) and continued fraction
    /// beyond: the test's reference (std has no erf).
    fn erf_f64(x: f64) -> f64 {
        let a = x.abs();
        let v = if a < 3.0 {
            let (mut term, mut sum, mut k) = (a, a, 0.0);
            while term.abs() > 1e-17 * sum.abs() {
                k += 1.0;
                term *= -a * a / k;
                sum += term / (2.0 * k + 1.0);
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(a) = exp(-a^2)/sqrt(pi) * 1/(a + 1/2/(a + 1/(a + 3/2/(a + ...)))).
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = (k as f64 / 2.0) / (a + f);
            }
            1.0 - (-a * a).exp() / std::f64::consts::PI.sqrt() / (a + f)
        };
        v.copysign(x)
    }

    #[test]
    fn par_filled_hands_each_chunk_zeroed_once() {
        for (n, chunk) in [(0, 4), (1, 4), (10, 3), (4096, 1000), (5, 0)] {
            let v = par_filled(n, chunk, |i, dst| {
                assert!(dst.iter().all(|&x| x == 0.0));
                for (j, x) in dst.iter_mut().enumerate() {
                    *x = (i * chunk.max(1) + j) as f32;
                }
            });
            assert_eq!(
                v,
                (0..n).map(|j| j as f32).collect::<Vec<_>>(),
                "n {n} chunk {chunk}"
            );
        }
    }

    #[test]
    fn maps_apply_the_function_elementwise() {
        let a: Vec<f32> = (0..1000).map(|i| i as f32 * 0.01 - 5.0).collect();
        let b: Vec<f32> = a.iter().map(|v| v * 0.5).collect();
        let mut d = vec![0f32; a.len()];
        map4(&mut d, &a, &b, &a, &b, |w, x, y, z| {
            w + 2.0 * x + 3.0 * y + 4.0 * z
        });
        assert!(d
            .iter()
            .zip(&a)
            .all(|(d, a)| (d - 7.0 * a).abs() <= 1e-5 * (1.0 + a.abs())));
        map1(&mut d, &a, exp);
        assert!(d
            .iter()
            .zip(&a)
            .all(|(d, a)| (*d as f64 - (*a as f64).exp()).abs() <= 2e-7 * (*a as f64).exp()));
    }
}
