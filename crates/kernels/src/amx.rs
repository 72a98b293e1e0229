//! bf16 matrix products on Intel AMX, the engine's `--precision bf16` path.
//!
//! AMX multiplies tiles held in eight tile registers: `tdpbf16ps C, A, B`
//! adds A (16 rows x 32 bf16) times B (16 rows of 16 bf16 pairs, the "VNNI"
//! layout: row r holds B[2r][n], B[2r+1][n] for each column n) into C
//! (16 x 16 f32). The products are exact and the sums are f32, so the only
//! rounding a bf16 path adds is that of its inputs to bf16.
//!
//! Everything here works on 32 x 32 blocks of C: four accumulator tiles
//! (0-3), two A tiles (4, 5: rows 0-15 and 16-31) and two B tiles (6, 7:
//! columns 0-15 and 16-31). Callers pad their operands to whole blocks.
//! The tiles are configured per thread at the start of each task
//! ([`TileScope`]); the compiler never uses tile registers itself, so their
//! contents survive between the `asm!` blocks of one task.

/// Whether this CPU and OS can run the AMX kernels (checked once: CPUID's
/// AMX-TILE and AMX-BF16 bits, then Linux's permission for the tile data).
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[allow(unused_unsafe)]
fn detect() -> bool {
    use std::arch::x86_64::__cpuid_count;
    // SAFETY: CPUID is available on every x86-64 CPU.
    let max_leaf = unsafe { __cpuid_count(0, 0) }.eax;
    if max_leaf < 7 {
        return false;
    }
    let leaf7 = unsafe { __cpuid_count(7, 0) };
    let (amx_bf16, amx_tile) = ((leaf7.edx >> 22) & 1 == 1, (leaf7.edx >> 24) & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    // Linux hands out the 8 KiB tile state only on request:
    // arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA), for the whole process.
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: a plain syscall; it reads its two integer arguments and clobbers rcx and r11.
    unsafe {
        std::arch::asm!("syscall", inlateout("rax") SYS_ARCH_PRCTL => ret, in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA, lateout("rcx") _, lateout("r11") _, options(nostack));
    }
    ret == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// f32 to bf16, rounding to nearest even (NaN stays NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = (bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16) as u16;
    // A select rather than a branch, so that loops over it vectorize.
    if x.is_nan() {
        ((bits >> 16) | 0x40) as u16
    } else {
        rounded
    }
}

/// bf16 back to f32 (exact).
pub fn from_bf16(x: u16) -> f32 {
    f32::from_bits((x as u32) << 16)
}

/// Depth of one A tile / B tile pair in bf16 elements along K: 32 (a full
/// 64-byte tile row), or a smaller even number when the whole K is smaller.
pub fn k_chunk(k: usize) -> usize {
    if k >= 32 {
        32
    } else {
        k.div_ceil(2) * 2
    }
}

/// The tile registers of the running thread, configured for K chunks of `kc`
/// bf16 and released again on drop. Bound to its thread (not Send or Sync),
/// and one at a time per thread: a second would reconfigure the first's tiles.
pub struct TileScope(std::marker::PhantomData<*const ()>);

thread_local! {
    static TILES_IN_USE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    bytes_per_row: [u16; 16],
    rows: [u8; 16],
}

impl TileScope {
    /// Call only when [`available`] is true.
    pub fn new(kc: usize) -> Self {
        assert!(
            available() && (2..=32).contains(&kc) && kc.is_multiple_of(2),
            "TileScope: AMX unavailable or bad chunk {kc}"
        );
        assert!(
            !TILES_IN_USE.with(|t| t.replace(true)),
            "TileScope: this thread's tiles are already in use"
        );
        let mut cfg = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            bytes_per_row: [0; 16],
            rows: [0; 16],
        };
        for t in 0..4 {
            cfg.bytes_per_row[t] = 64;
            cfg.rows[t] = 16;
        }
        for t in 4..6 {
            cfg.bytes_per_row[t] = (kc * 2) as u16;
            cfg.rows[t] = 16;
        }
        for t in 6..8 {
            cfg.bytes_per_row[t] = 64;
            cfg.rows[t] = (kc / 2) as u8;
        }
        // SAFETY: AMX is available (asserted); the config is a valid palette-1 layout.
        unsafe { std::arch::asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly)) };
        TileScope(std::marker::PhantomData)
    }

    /// Clears the four accumulators.
    pub fn zero(&self) {
        // SAFETY: tiles are configured (self exists).
        unsafe {
            std::arch::asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem)
            )
        };
    }

    /// Adds one K chunk: A rows 0-31 at `a` (row stride `lda` elements, the
    /// second tile 16 rows on) times B at `b` (pair-row stride `ldb`
    /// elements, the second tile 32 elements = 16 columns on).
    ///
    /// # Safety
    /// `a` must point at 32 readable rows of `kc` bf16 (stride `lda`), and `b`
    /// at `kc / 2` readable rows of 64 bf16 (stride `ldb`).
    #[inline(always)]
    pub unsafe fn chunk(&self, a: *const u16, lda: usize, b: *const u16, ldb: usize) {
        let (lda_bytes, ldb_bytes) = (lda * 2, ldb * 2);
        // SAFETY: see the function's contract.
        unsafe {
            std::arch::asm!(
                "tileloadd tmm4, [{a0} + {sa}]",
                "tileloadd tmm5, [{a1} + {sa}]",
                "tileloadd tmm6, [{b0} + {sb}]",
                "tileloadd tmm7, [{b1} + {sb}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a,
                a1 = in(reg) a.add(16 * lda),
                sa = in(reg) lda_bytes,
                b0 = in(reg) b,
                b1 = in(reg) b.add(32),
                sb = in(reg) ldb_bytes,
                options(nostack, readonly),
            );
        }
    }

    /// Stores the 32 x 32 f32 block at `c` (row stride `ldc` floats).
    ///
    /// # Safety
    /// `c` must point at 32 writable rows of 32 f32 (stride `ldc`).
    #[inline(always)]
    pub unsafe fn store(&self, c: *mut f32, ldc: usize) {
        let s = ldc * 4;
        // SAFETY: see the function's contract.
        unsafe {
            std::arch::asm!(
                "tilestored [{c00} + {s}], tmm0",
                "tilestored [{c01} + {s}], tmm1",
                "tilestored [{c10} + {s}], tmm2",
                "tilestored [{c11} + {s}], tmm3",
                c00 = in(reg) c,
                c01 = in(reg) c.add(16),
                c10 = in(reg) c.add(16 * ldc),
                c11 = in(reg) c.add(16 * ldc + 16),
                s = in(reg) s,
                options(nostack),
            );
        }
    }
}

impl Drop for TileScope {
    fn drop(&mut self) {
        // SAFETY: releases the tile state this scope configured.
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
        TILES_IN_USE.with(|t| t.set(false));
    }
}

/// C (m x n, row stride ldc) = A (m x k, bf16, row stride lda) times B given
/// in the VNNI layout (k/2 pair rows of n pairs, pair-row stride ldb).
/// m and n must be multiples of 32 and k of [`k_chunk`]`(k)`; the rows of C
/// are split over rayon's threads in 32-row bands.
pub fn gemm_bf16(
    c: &mut [f32],
    ldc: usize,
    a: &[u16],
    lda: usize,
    b: &[u16],
    ldb: usize,
    m: usize,
    n: usize,
    k: usize,
) {
    use rayon::prelude::*;
    let kc = k_chunk(k);
    assert!(
        m.is_multiple_of(32)
            && n.is_multiple_of(32)
            && k.is_multiple_of(kc)
            && lda >= k
            && ldb >= 2 * n
            && ldc >= n
    );
    assert!(
        a.len() >= (m - 1) * lda + k
            && b.len() >= (k / 2 - 1) * ldb + 2 * n
            && c.len() >= (m - 1) * ldc + n
    );
    c.par_chunks_mut(32 * ldc)
        .take(m / 32)
        .enumerate()
        .for_each(|(band, c_band)| {
            let tiles = TileScope::new(kc);
            for j in (0..n).step_by(32) {
                tiles.zero();
                for kk in (0..k).step_by(kc) {
                    // SAFETY: rows band*32.. of A and pair rows kk/2.. of B, columns j..j+32, are
                    // inside the slices (asserted above).
                    unsafe {
                        tiles.chunk(
                            a.as_ptr().add(band * 32 * lda + kk),
                            lda,
                            b.as_ptr().add(kk / 2 * ldb + 2 * j),
                            ldb,
                        )
                    };
                }
                // SAFETY: the band holds 32 rows of ldc floats, columns j..j+32 < n <= ldc.
                unsafe { tiles.store(c_band.as_mut_ptr().add(j), ldc) };
            }
        });
}

fn round_up(x: usize, to: usize) -> usize {
    x.div_ceil(to) * to
}

/// A convolution's weights as AMX's A operand, one (Cout_pad, Cin_pad) bf16 matrix per tap
/// (zero-padded to whole tiles and K chunks). A layer makes them once (its first bf16 call)
/// instead of converting its weights on every call.
pub struct ConvWeights {
    a: Vec<u16>,
    /// (Cout, Cin, kh, kw) of the f32 weights they were made from.
    shape: (usize, usize, usize, usize),
}

impl ConvWeights {
    /// From the (Cout, Cin, kh, kw) f32 weights, row-major.
    pub fn new(weights: &[f32], shape: (usize, usize, usize, usize)) -> Self {
        use rayon::prelude::*;
        let (cout, cin, kh, kw) = shape;
        assert_eq!(
            weights.len(),
            cout * cin * kh * kw,
            "ConvWeights: {} values for {shape:?}",
            weights.len()
        );
        let cin_pad = round_up(cin, k_chunk(cin));
        let (cout_pad, taps) = (round_up(cout, 32), kh * kw);
        let mut a = vec![0u16; taps * cout_pad * cin_pad];
        if cout_pad * cin_pad > 0 {
            a.par_chunks_mut(cout_pad * cin_pad)
                .enumerate()
                .for_each(|(t, at)| {
                    for o in 0..cout {
                        for c in 0..cin {
                            at[o * cin_pad + c] = to_bf16(weights[(o * cin + c) * taps + t]);
                        }
                    }
                });
        }
        Self { a, shape }
    }

    pub fn shape(&self) -> (usize, usize, usize, usize) {
        self.shape
    }
}

/// conv2d in bf16 on AMX: x (N, Cin, H, W) f32 with `weights` (made from the (Cout, Cin,
/// kh, kw) f32 weights) and the bias (Cout); square padding and stride.
///
/// The same tap decomposition as the f32 kernel (kernels.rs): the input is
/// copied once into s x s zero-padded phase planes, here in bf16 with channel
/// pairs interleaved (pair, pixel, 2), which is exactly AMX's B layout, so
/// every tap's B tiles load straight from the planes at the tap's offset.
/// Each 32 x 32 block of the "wide" output (Cout x Hout*Wq) keeps its four
/// accumulators over all taps and channel chunks; a task's column block is stored
/// to a buffer of its own and written, cropped to Wout columns with the bias (and
/// ReLU) applied, straight into the output while it is in cache.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_bf16(
    x: &[f32],
    weights: &ConvWeights,
    bias: &[f32],
    (n, cin, h, wd): (usize, usize, usize, usize),
    padding: usize,
    stride: usize,
    relu: bool,
) -> Vec<f32> {
    use rayon::prelude::*;
    let (cout, _, kh, kw) = weights.shape;
    let (s, p) = (stride, padding);
    let (hp, wp) = (h + 2 * p, wd + 2 * p);
    let (hout, wout) = ((hp - kh) / s + 1, (wp - kw) / s + 1);
    // One extra row keeps every tap's shifted view inside its plane; 32 more pixels cover the
    // wide map's padding to whole blocks.
    let (hq, wq) = (hp.div_ceil(s) + 1, wp.div_ceil(s));
    let plane_px = hq * wq + 32;
    let kc = k_chunk(cin);
    let cin_pad = round_up(cin, kc);
    let pairs = cin_pad / 2;
    let ldb = 2 * plane_px;
    let cout_pad = round_up(cout, 32);
    let wide = hout * wq;
    let mut planes = vec![0u16; s * s * pairs * ldb];
    let mut out = vec![0f32; n * cout * hout * wout];
    let out_at = super::common::SendPtr(out.as_mut_ptr());
    let blocks = wide.div_ceil(32);
    let per_task = blocks.div_ceil(4 * rayon::current_num_threads()).max(1);
    for b in 0..n {
        let xb = &x[b * cin * h * wd..(b + 1) * cin * h * wd];
        planes
            .par_chunks_mut(ldb)
            .enumerate()
            .for_each(|(i, dstp)| {
                let (phase, pair) = (i / pairs, i % pairs);
                fill_pair_plane(
                    dstp,
                    xb,
                    2 * pair,
                    (cin, h, wd),
                    p,
                    s,
                    (phase / s, phase % s),
                    wq,
                );
            });
        let (planes, a) = (&planes, &weights.a);
        (0..blocks.div_ceil(per_task))
            .into_par_iter()
            .for_each_init(Vec::new, |block: &mut Vec<f32>, task| {
                let tiles = TileScope::new(kc);
                block.resize(cout_pad * 32, 0.0);
                for blk in task * per_task..((task + 1) * per_task).min(blocks) {
                    let j = blk * 32;
                    for m in (0..cout_pad).step_by(32) {
                        tiles.zero();
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let at = a[((ky * kw + kx) * cout_pad + m) * cin_pad..].as_ptr();
                                let offset = ((ky % s) * s + kx % s) * pairs * ldb
                                    + 2 * ((ky / s) * wq + kx / s + j);
                                for kk in (0..cin_pad).step_by(kc) {
                                    // SAFETY: A rows m..m+32 of this tap, chunk kk, lie inside `a`;
                                    // B pair rows kk/2..kk/2+kc/2 of the tap's phase plane, 32
                                    // pixels from column (ky/s)*wq + kx/s + j < hq*wq + 31, lie
                                    // inside `planes` (plane_px has 32 pixels of slack).
                                    unsafe {
                                        tiles.chunk(
                                            at.add(kk),
                                            cin_pad,
                                            planes.as_ptr().add(offset + kk / 2 * ldb),
                                            ldb,
                                        )
                                    };
                                }
                            }
                        }
                        // SAFETY: rows m..m+32 of the block buffer (cout_pad x 32).
                        unsafe { tiles.store(block.as_mut_ptr().add(m * 32), 32) };
                    }
                    // Wide column q = row * wq + col is output (row, col) where col < wout.
                    let end = (j + 32).min(wide);
                    for (o, src) in block.chunks_exact(32).take(cout).enumerate() {
                        for (q, row, col, len) in super::common::output_runs(j, end, wq, wout) {
                            // SAFETY: output row `row` of channel o of image b, columns
                            // col..col+len: only this block maps to them.
                            let dst = unsafe {
                                std::slice::from_raw_parts_mut(
                                    out_at.get().add(((b * cout + o) * hout + row) * wout + col),
                                    len,
                                )
                            };
                            for (d, &v) in dst.iter_mut().zip(&src[q - j..q - j + len]) {
                                *d = if relu {
                                    (v + bias[o]).max(0.0)
                                } else {
                                    v + bias[o]
                                };
                            }
                        }
                    }
                }
            });
    }
    out
}

/// Fills one channel pair's phase plane (py, px): pixel q holds channels c0
/// and c0 + 1 (zero past cin) of padded pixel (y, x) = (s (q / wq) + py,
/// s (q % wq) + px), as bf16 pairs. `dst` must start zeroed: every image writes
/// the same positions, so the padding stays zero.
#[allow(clippy::too_many_arguments)]
fn fill_pair_plane(
    dst: &mut [u16],
    x: &[f32],
    c0: usize,
    (cin, h, w): (usize, usize, usize),
    p: usize,
    s: usize,
    (py, px): (usize, usize),
    wq: usize,
) {
    // Input columns ix with (ix + p) % s == px land at column (ix + p) / s.
    let first = (px + s - p % s) % s;
    if first >= w || c0 >= cin {
        return;
    }
    let zeros = vec![0f32; w];
    let channel = |c: usize, iy: usize| {
        if c < cin {
            &x[(c * h + iy) * w..(c * h + iy + 1) * w]
        } else {
            &zeros[..]
        }
    };
    for iy in 0..h {
        let y = iy + p;
        if y % s != py {
            continue;
        }
        let (r0, r1) = (channel(c0, iy), channel(c0 + 1, iy));
        let at = (y / s) * wq + (first + p) / s;
        let row = &mut dst[2 * at..];
        if s == 1 {
            // The common case as one straight loop the compiler vectorizes.
            for ((d, &a), &b) in row.chunks_exact_mut(2).zip(r0).zip(r1) {
                d[0] = to_bf16(a);
                d[1] = to_bf16(b);
            }
        } else {
            for ((d, &a), &b) in row
                .chunks_exact_mut(2)
                .zip(r0[first..].iter().step_by(s))
                .zip(r1[first..].iter().step_by(s))
            {
                d[0] = to_bf16(a);
                d[1] = to_bf16(b);
            }
        }
    }
}

/// Linear weights wt (in, out) as AMX's B operand: bf16 pair rows (values k and k+1 of
/// each output side by side), `out` padded to whole tiles and `in` to the K chunk. A layer
/// packs its weights once (the first bf16 call) instead of on every call.
pub struct PackedB {
    data: Vec<u16>,
    inner: usize,
    out: usize,
}

impl PackedB {
    pub fn new(wt: &[f32], inner: usize, out: usize) -> Self {
        use rayon::prelude::*;
        if inner == 0 || out == 0 {
            // Nothing to multiply (linear_bf16 returns the bias alone).
            return Self {
                data: Vec::new(),
                inner,
                out,
            };
        }
        let (k_pad, out_pad) = (round_up(inner, k_chunk(inner)), round_up(out, 32));
        let ldb = 2 * out_pad;
        let mut data = vec![0u16; k_pad / 2 * ldb];
        data.par_chunks_mut(ldb).enumerate().for_each(|(r, row)| {
            for j in 0..2 {
                let k = 2 * r + j;
                if k < inner {
                    for (n, &v) in wt[k * out..(k + 1) * out].iter().enumerate() {
                        row[2 * n + j] = to_bf16(v);
                    }
                }
            }
        });
        Self { data, inner, out }
    }

    /// (in, out) of the weights.
    pub fn shape(&self) -> (usize, usize) {
        (self.inner, self.out)
    }
}

/// y (rows, out) = x (rows, in) times the packed weights (in, out) plus `bias` (out), in
/// bf16 on AMX: A is x rounded to bf16.
pub fn linear_bf16(x: &[f32], wt: &PackedB, bias: &[f32], rows: usize) -> Vec<f32> {
    use rayon::prelude::*;
    let (inner, out) = wt.shape();
    if rows == 0 || out == 0 || inner == 0 {
        // Nothing to multiply: the bias per row (or nothing).
        return (0..rows).flat_map(|_| bias.iter().copied()).collect();
    }
    let kc = k_chunk(inner);
    let (k_pad, rows_pad, out_pad) = (round_up(inner, kc), round_up(rows, 32), round_up(out, 32));
    // A: each row of x rounded to bf16, zero-padded to k_pad.
    let mut a = vec![0u16; rows_pad * k_pad];
    a.par_chunks_mut(k_pad)
        .zip(x.par_chunks(inner))
        .for_each(|(d, s)| {
            super::fastmath::vectorized(
                #[inline(always)]
                || {
                    for (d, &v) in d.iter_mut().zip(s) {
                        *d = to_bf16(v);
                    }
                },
            )
        });
    let mut c = vec![0f32; rows_pad * out_pad];
    gemm_bf16(
        &mut c,
        out_pad,
        &a,
        k_pad,
        &wt.data,
        2 * out_pad,
        rows_pad,
        out_pad,
        k_pad,
    );
    let mut y = vec![0f32; rows * out];
    y.par_chunks_mut(out)
        .zip(c.par_chunks(out_pad))
        .for_each(|(d, s)| {
            for ((d, &v), &bv) in d.iter_mut().zip(s).zip(bias) {
                *d = v + bv;
            }
        });
    y
}

/// softmax(q k^T) v per head in bf16 on AMX: q (heads, l, d) already scaled,
/// k and v (heads, lk, d), all f32, d a multiple of 32. Per head, k is packed
/// as B of the scores (k^T in pair rows) and v as B of the output; each task
/// takes 32 query rows: their scores (32 x lk, f32), the softmax in f32
/// rounded to bf16 as A, then 32 x d outputs. Memory is linear in lk.
pub fn attention_bf16(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    heads: usize,
    l: usize,
    lk: usize,
    d: usize,
) -> Vec<f32> {
    use rayon::prelude::*;
    assert!(
        d.is_multiple_of(32)
            && d > 0
            && lk > 0
            && q.len() == heads * l * d
            && k.len() == heads * lk * d
            && v.len() == heads * lk * d
    );
    let lk_pad = round_up(lk, 32);
    // Per head: kp (d/2 pair rows of lk_pad pairs) = B of q k^T; vp (lk_pad/2 pair rows of d
    // pairs) = B of p v. Padded keys are zero in both.
    let (kp_len, vp_len) = (d / 2 * 2 * lk_pad, lk_pad / 2 * 2 * d);
    let mut kp = vec![0u16; heads * kp_len];
    let mut vp = vec![0u16; heads * vp_len];
    kp.par_chunks_mut(kp_len)
        .zip(k.par_chunks(lk * d))
        .for_each(|(dst, kh)| {
            for (n, row) in kh.chunks_exact(d).enumerate() {
                for (c, &x) in row.iter().enumerate() {
                    dst[(c / 2) * 2 * lk_pad + 2 * n + c % 2] = to_bf16(x);
                }
            }
        });
    vp.par_chunks_mut(vp_len)
        .zip(v.par_chunks(lk * d))
        .for_each(|(dst, vh)| {
            for (key, row) in vh.chunks_exact(d).enumerate() {
                let base = (key / 2) * 2 * d + key % 2;
                for (c, &x) in row.iter().enumerate() {
                    dst[base + 2 * c] = to_bf16(x);
                }
            }
        });
    let mut out = vec![0f32; heads * l * d];
    // One task per head and block of 32 query rows (the tile scope lives inside the leaf).
    let tasks: Vec<(usize, usize, &mut [f32])> = out
        .chunks_mut(l * d)
        .enumerate()
        .flat_map(|(h, oh)| {
            oh.chunks_mut(32 * d)
                .enumerate()
                .map(move |(blk, dst)| (h, blk, dst))
        })
        .collect();
    tasks.into_par_iter().for_each(|(h, blk, dst)| {
        let (kp, vp) = (
            &kp[h * kp_len..(h + 1) * kp_len],
            &vp[h * vp_len..(h + 1) * vp_len],
        );
        let q0 = blk * 32;
        let n_rows = 32.min(l - q0);
        let mut qa = vec![0u16; 32 * d];
        for r in 0..n_rows {
            let src = &q[(h * l + q0 + r) * d..][..d];
            for (a, &x) in qa[r * d..(r + 1) * d].iter_mut().zip(src) {
                *a = to_bf16(x);
            }
        }
        let mut scores = vec![0f32; 32 * lk_pad];
        let tiles = TileScope::new(32);
        for j in (0..lk_pad).step_by(32) {
            tiles.zero();
            for kk in (0..d).step_by(32) {
                // SAFETY: qa is 32 x d (kk + 32 <= d); kp has d/2 pair rows of 2*lk_pad, the 32
                // columns j.. inside.
                unsafe {
                    tiles.chunk(
                        qa.as_ptr().add(kk),
                        d,
                        kp.as_ptr().add(kk / 2 * 2 * lk_pad + 2 * j),
                        2 * lk_pad,
                    )
                };
            }
            // SAFETY: scores is 32 x lk_pad, columns j..j+32.
            unsafe { tiles.store(scores.as_mut_ptr().add(j), lk_pad) };
        }
        let mut pa = vec![0u16; 32 * lk_pad];
        let mut prob = vec![0f32; lk];
        for r in 0..n_rows {
            // The softmax in f32 vector loops (a scalar exp here took most of the kernel's time).
            super::fused::softmax_row(&mut prob, &scores[r * lk_pad..r * lk_pad + lk]);
            for (p, &x) in pa[r * lk_pad..r * lk_pad + lk].iter_mut().zip(&prob) {
                *p = to_bf16(x);
            }
        }
        let mut o = vec![0f32; 32 * d];
        for jd in (0..d).step_by(32) {
            tiles.zero();
            for kk in (0..lk_pad).step_by(32) {
                // SAFETY: pa is 32 x lk_pad; vp has lk_pad/2 pair rows of 2*d, columns jd.. inside.
                unsafe {
                    tiles.chunk(
                        pa.as_ptr().add(kk),
                        lk_pad,
                        vp.as_ptr().add(kk / 2 * 2 * d + 2 * jd),
                        2 * d,
                    )
                };
            }
            // SAFETY: o is 32 x d, columns jd..jd+32.
            unsafe { tiles.store(o.as_mut_ptr().add(jd), d) };
        }
        dst.copy_from_slice(&o[..n_rows * d]);
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounding() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between bf16 1.0 and 1.0078125: ties to even (1.0).
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0);
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    /// gemm_bf16 against f32 sums of the same bf16-rounded operands, for
    /// several shapes and chunk depths (including K below one full chunk).
    #[test]
    fn gemm_matches_f32_sums_of_bf16_operands() {
        if !available() {
            eprintln!("skipped: this CPU has no AMX");
            return;
        }
        let mut seed = 7u64;
        let mut rand = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        for &(m, n, k) in &[
            (32, 32, 32),
            (64, 96, 64),
            (32, 64, 4),
            (96, 32, 10),
            (32, 32, 160),
        ] {
            let (lda, ldb, ldc) = (k + 2, 2 * n + 6, n + 3);
            let a: Vec<u16> = (0..m * lda).map(|_| to_bf16(rand())).collect();
            let b: Vec<u16> = (0..k / 2 * ldb).map(|_| to_bf16(rand())).collect();
            let mut c = vec![f32::NAN; m * ldc];
            gemm_bf16(&mut c, ldc, &a, lda, &b, ldb, m, n, k);
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k)
                        .map(|kk| {
                            from_bf16(a[i * lda + kk]) as f64
                                * from_bf16(b[kk / 2 * ldb + 2 * j + kk % 2]) as f64
                        })
                        .sum();
                    let got = c[i * ldc + j] as f64;
                    assert!(
                        (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                        "{m}x{n}x{k} at ({i},{j}): {got} vs {want}"
                    );
                }
            }
        }
    }

    fn rounded(v: &[f32]) -> Vec<f32> {
        v.iter().map(|&x| from_bf16(to_bf16(x))).collect()
    }

    /// conv2d_bf16 against candle's f32 conv2d of the bf16-rounded input and
    /// weights (so only the summation order differs), over the model's shapes
    /// and odd ones: strides 1-3, paddings, 1xk and kx1 kernels, channel counts
    /// around the chunk sizes, several column blocks and output-channel blocks.
    #[test]
    fn conv2d_matches_f32_conv_of_bf16_operands() {
        use crate::tests::values;
        use candle_core::{Device, Tensor};
        if !available() {
            eprintln!("skipped: this CPU has no AMX");
            return;
        }
        let dev = Device::Cpu;
        // The f32 kernel's cases, plus channel counts around the AMX chunk and tile sizes.
        let tiles = [
            (1, 64, 96, 37, 45, 3, 3, 1, 1),
            (1, 33, 40, 19, 21, 3, 3, 1, 2),
            (1, 17, 33, 11, 13, 1, 1, 0, 1),
        ];
        let cases: Vec<_> = crate::tests::CONV_CASES
            .iter()
            .chain(&tiles)
            .copied()
            .collect();
        for (i, &(n, cin, cout, h, w, kh, kw, p, s)) in cases.iter().enumerate() {
            let seed = 900 + 3 * i as u64;
            let (xv, wv, bv) = (
                values(n * cin * h * w, seed),
                values(cout * cin * kh * kw, seed + 1),
                values(cout, seed + 2),
            );
            let x = Tensor::from_vec(rounded(&xv), (n, cin, h, w), &dev).unwrap();
            let wt = Tensor::from_vec(rounded(&wv), (cout, cin, kh, kw), &dev).unwrap();
            let b = Tensor::from_vec(bv.clone(), (1, cout, 1, 1), &dev).unwrap();
            let want = x
                .conv2d(&wt, p, s, 1, 1)
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            let (hout, wout) = ((h + 2 * p - kh) / s + 1, (w + 2 * p - kw) / s + 1);
            assert_eq!(want.dims(), &[n, cout, hout, wout]);
            let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let got = conv2d_bf16(
                &xv,
                &ConvWeights::new(&wv, (cout, cin, kh, kw)),
                &bv,
                (n, cin, h, w),
                p,
                s,
                i % 2 == 1,
            );
            let want: Vec<f32> = if i % 2 == 1 {
                want.iter().map(|v| v.max(0.0)).collect()
            } else {
                want
            };
            assert_eq!(got.len(), want.len(), "case {i}");
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            let diff = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
            assert!(
                diff <= 1e-5 * scale,
                "case {i} {:?}: max diff {diff}",
                cases[i]
            );
        }
    }

    /// linear_bf16 against the f32 product of the bf16-rounded operands.
    #[test]
    fn linear_matches_f32_product_of_bf16_operands() {
        use crate::tests::values;
        if !available() {
            eprintln!("skipped: this CPU has no AMX");
            return;
        }
        for (i, &(rows, inner, out)) in [(1, 3, 5), (37, 64, 96), (100, 33, 7), (64, 384, 40)]
            .iter()
            .enumerate()
        {
            let seed = 40 + 3 * i as u64;
            let (x, wt, bias) = (
                values(rows * inner, seed),
                values(inner * out, seed + 1),
                values(out, seed + 2),
            );
            let (xr, wr) = (rounded(&x), rounded(&wt));
            let got = linear_bf16(&x, &PackedB::new(&wt, inner, out), &bias, rows);
            for r in 0..rows {
                for o in 0..out {
                    let want: f64 = bias[o] as f64
                        + (0..inner)
                            .map(|k| xr[r * inner + k] as f64 * wr[k * out + o] as f64)
                            .sum::<f64>();
                    let g = got[r * out + o] as f64;
                    assert!(
                        (g - want).abs() <= 1e-5 * (1.0 + want.abs()),
                        "case {i} ({r},{o}): {g} vs {want}"
                    );
                }
            }
        }
    }

    /// attention_bf16 against the same arithmetic in f64: scores of the
    /// bf16-rounded q and k, softmax, probabilities rounded to bf16, times the
    /// bf16-rounded v. Several heads, query counts off the 32-row blocks, key
    /// counts off the 32-key tiles.
    #[test]
    fn attention_matches_f64_on_bf16_operands() {
        use crate::tests::values;
        if !available() {
            eprintln!("skipped: this CPU has no AMX");
            return;
        }
        for (i, &(heads, l, lk, d)) in [(2, 37, 45, 32), (1, 64, 64, 64), (3, 5, 100, 64)]
            .iter()
            .enumerate()
        {
            let seed = 600 + 3 * i as u64;
            let (q, k, v) = (
                values(heads * l * d, seed),
                values(heads * lk * d, seed + 1),
                values(heads * lk * d, seed + 2),
            );
            let q: Vec<f32> = q.iter().map(|x| x * 2.0).collect();
            let got = attention_bf16(&q, &k, &v, heads, l, lk, d);
            let r = |x: f32| from_bf16(to_bf16(x)) as f64;
            for h in 0..heads {
                for qi in 0..l {
                    let s: Vec<f64> = (0..lk)
                        .map(|n| {
                            (0..d)
                                .map(|c| r(q[(h * l + qi) * d + c]) * r(k[(h * lk + n) * d + c]))
                                .sum()
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for c in 0..d {
                        let want: f64 = (0..lk)
                            .map(|n| r((e[n] / z) as f32) * r(v[(h * lk + n) * d + c]))
                            .sum();
                        let g = got[(h * l + qi) * d + c] as f64;
                        assert!(
                            (g - want).abs() <= 2e-3 * (1.0 + want.abs()) / 64.0,
                            "case {i} head {h} q {qi} c {c}: {g} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
