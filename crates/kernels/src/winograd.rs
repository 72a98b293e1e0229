//! Winograd F(2x2, 3x3) for the f32 3x3 stride-1 convolutions (Lavin and Gray, "Fast
//! Algorithms for Convolutional Neural Networks", 2016). Each 2x2 block of outputs (a tile)
//! is A^T [(G g G^T) . (B^T d B)] A of the 4x4 input patch d under it, `.` elementwise, so
//! the sums over input channels become 16 GEMMs (one per point of the transformed tile)
//! over a quarter of the pixels: 16 / 36 of the multiplications of the nine per-tap GEMMs.
//! The transforms are additions (and halves in G, exact in f32); the result differs from
//! the per-tap GEMMs by rounding only (tested within 1e-5 of the output's scale).
//!
//! kernels::conv_taps_io fills a band's zero-padded input planes; [`band`] splits the band's
//! tiles into blocks, one task per block (and part of the output channels on small maps):
//! the block's patches transformed into V (16 x Cin x tiles), the 16 GEMMs against the
//! layer's transformed weights U (16 x Cout x Cin, made once) into M (16 x Cout x tiles),
//! M transformed back into the tiles' outputs, bias added, ReLU when asked.

use super::matmul::{matmul, MatRef, Parallelism};
use rayon::prelude::*;

use super::common::{output_channel_part, SendPtr, GEMM_TILE};
use super::fastmath::Isa;
#[cfg(target_arch = "x86_64")]
use super::fastmath::{load_first8, store_first8};

/// Points of a transformed tile (4 x 4).
const POINTS: usize = 16;
/// Tiles the transforms handle at once (one AVX-512 register of lanes).
const LANES: usize = 16;
/// Floats of V and M a task aims at: one core's L2 (2 MB on the Xeon, 512 KB on Zen 3),
/// within 64K-512K floats. Many tiles make long GEMMs, whose packed weights are reused over more
/// columns; too many spill the task's buffers out of cache (on Zen 3, 2 MB tasks ran the
/// 96 -> 64 3x3 convolution at 128x192 8-15 % slower than 512 KB ones; a quarter of L2 was
/// slower again).
fn task_floats() -> usize {
    (super::fastmath::l2_cache_bytes() / std::mem::size_of::<f32>()).clamp(64 << 10, 512 << 10)
}
/// Whether a 3x3 stride-1 convolution of `cin` -> `cout` channels is worth the transforms
/// (else the per-tap GEMMs or the direct loops): the GEMMs' work grows with cin x cout, the
/// transforms' with cin + cout, so the test is on their ratio, the channels' harmonic mean
/// 2 cin cout / (cin + cout), at least 36. Measured (scratch timings, one Zen 3 core, 1 and
/// 2 threads, medians of 11): faster at 48 -> 31 (128x192: 12.7 vs 19.2 ms), 32 -> 48,
/// 96 -> 32 (15.2 vs 22.0 ms), 112 -> 32 (3.6 vs 6.5 ms); a tie at 24 -> 24 and 32 -> 32,
/// slower at 16 -> 16 (those go to the direct loops, 32 -> 32 to the tap GEMMs). The earlier rule (both at least 48) left the GRUs'
/// 96/112 -> 32 out. kernels::conv_path tries the direct loops first (48 -> 31 stays there:
/// after their 12-accumulator rewrite, 14.0 ms against Winograd's 12.5, and no change over a
/// whole Motorcycle run when it moved).
pub(super) fn worth_it(cin: usize, cout: usize) -> bool {
    2 * cin * cout >= 36 * (cin + cout)
}

/// A layer's 3x3 weights transformed, U = G g G^T per (output, input) channel pair, point
/// major: point p's Cout x Cin matrix, row-major, at p * Cout * Cin.
pub struct WinogradWeights {
    shape: (usize, usize, usize, usize),
    values: Vec<f32>,
}

/// G of F(2x2, 3x3): the 4x3 matrix taking a 3-tap kernel to the 4 points.
const G: [[f32; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

impl WinogradWeights {
    pub fn new(raw: &[f32], shape: (usize, usize, usize, usize)) -> Self {
        let (cout, cin, kh, kw) = shape;
        assert!(
            (kh, kw) == (3, 3) && raw.len() == cout * cin * 9,
            "WinogradWeights: {shape:?} is not a 3x3 kernel of {} values",
            raw.len()
        );
        let matrix = cout * cin;
        let mut values = vec![0f32; POINTS * matrix];
        values
            .par_chunks_mut(matrix.max(1))
            .enumerate()
            .for_each(|(p, u)| {
                let (gi, gj) = (G[p / 4], G[p % 4]);
                for (oc, v) in u.iter_mut().enumerate() {
                    let g = &raw[oc * 9..oc * 9 + 9];
                    let mut acc = 0f32;
                    for a in 0..3 {
                        let row = gj[0] * g[a * 3] + gj[1] * g[a * 3 + 1] + gj[2] * g[a * 3 + 2];
                        acc += gi[a] * row;
                    }
                    *v = acc;
                }
            });
        WinogradWeights { shape, values }
    }

    pub fn shape(&self) -> (usize, usize, usize, usize) {
        self.shape
    }

    pub fn values(&self) -> &[f32] {
        &self.values
    }

    pub fn into_values(self) -> Vec<f32> {
        self.values
    }
}

/// Where a band's input and output lie.
pub(super) struct Band {
    /// Input channels, each a plane of `hq` x `wq` (zero-padded: output (r, c) reads plane
    /// rows r..r+3 and columns c..c+3).
    pub cin: usize,
    pub hq: usize,
    pub wq: usize,
    /// Output rows and columns of the band.
    pub rows: usize,
    pub wout: usize,
    /// Output channel o's row r goes to dst at (o * dst_rows + row_off + r) * wout.
    pub dst: SendPtr,
    pub dst_rows: usize,
    pub row_off: usize,
}

/// Convolves one band: `u` the layer's transformed weights (16 x Cout x Cin), `bias` (Cout).
pub(super) fn band(planes: &[f32], b: &Band, u: &[f32], bias: &[f32], relu: bool) {
    let (cin, cout) = (b.cin, bias.len());
    assert!(
        planes.len() >= cin * b.hq * b.wq && u.len() == POINTS * cout * cin,
        "winograd::band: planes or weights too short"
    );
    assert!(
        b.rows + 3 <= b.hq && b.wout + 2 <= b.wq,
        "winograd::band: planes of {}x{} do not hold {}x{} outputs",
        b.hq,
        b.wq,
        b.rows,
        b.wout
    );
    let tile_cols = b.wout.div_ceil(2);
    let tiles = b.rows.div_ceil(2) * tile_cols;
    if tiles == 0 || cout == 0 {
        return;
    }
    let threads = rayon::current_num_threads();
    // Tiles per task: V and M within task_floats(), a multiple of the GEMM's tile, but no more
    // than a thread's share of the band.
    let fit = (task_floats() / (POINTS * (cin + cout))).max(LANES);
    let fit = if fit >= GEMM_TILE {
        fit / GEMM_TILE * GEMM_TILE
    } else {
        fit / LANES * LANES
    };
    let block = fit
        .min(tiles.div_ceil(threads).next_multiple_of(LANES))
        .max(LANES);
    let block = super::common::whole_rounds(tiles, block, LANES);
    let blocks = tiles.div_ceil(block);
    // Few blocks (small maps): output channels split too, each part transforming the
    // block's patches again (cheap next to its GEMMs).
    let m_rows = output_channel_part(cout, blocks);
    let m_splits = cout.div_ceil(m_rows);
    (0..blocks * m_splits)
        .into_par_iter()
        .for_each_init(Vec::new, |buf: &mut Vec<f32>, task| {
            let (blk, m0) = (task / m_splits, (task % m_splits) * m_rows);
            let rows_m = m_rows.min(cout - m0);
            let t0 = blk * block;
            let len = block.min(tiles - t0);
            buf.resize(POINTS * (cin + rows_m) * len, 0.0);
            let (v, m) = buf.split_at_mut(POINTS * cin * len);
            transform_input(planes, b, tile_cols, t0, len, v);
            for p in 0..POINTS {
                let lhs = u[(p * cout + m0) * cin..].as_ptr();
                let rhs = v[p * cin * len..].as_ptr();
                let dst = m[p * rows_m * len..].as_mut_ptr();
                // SAFETY: dst is this task's rows_m x len part of M, lhs a row-major rows_m x cin
                // matrix inside U (rows m0..), rhs the cin x len matrix of point p inside V.
                unsafe {
                    matmul(
                        (rows_m, len, cin),
                        dst,
                        len,
                        false,
                        MatRef::rows(lhs, cin),
                        MatRef::rows(rhs, len),
                        Parallelism::None,
                    );
                }
            }
            transform_output(
                m,
                b,
                tile_cols,
                t0,
                len,
                (m0, rows_m),
                &bias[m0..m0 + rows_m],
                relu,
            );
        });
}

/// Runs of tiles t0..t0 + len within one tile row, at most LANES long: (first index in the
/// block, tile row, tile column, count).
fn runs(
    tile_cols: usize,
    t0: usize,
    len: usize,
) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    let mut j = 0;
    std::iter::from_fn(move || {
        if j >= len {
            return None;
        }
        let t = t0 + j;
        let (ty, tx) = (t / tile_cols, t % tile_cols);
        let n = LANES.min(len - j).min(tile_cols - tx);
        let run = (j, ty, tx, n);
        j += n;
        Some(run)
    })
}

/// V (16 x Cin x len) of the block's tiles: B^T d B of each channel's 4x4 patch, with
/// B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]: the rows' combination
/// first, then the columns'. Both paths do the same operations in the same order (equal bit
/// for bit, tested).
fn transform_input(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    v: &mut [f32],
) {
    assert!(
        v.len() == POINTS * b.cin * len,
        "winograd: V has the wrong size"
    );
    input_on(Isa::best(), planes, b, tile_cols, t0, len, v)
}

fn input_on(
    isa: Isa,
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    v: &mut [f32],
) {
    match isa {
        // SAFETY: the CPU has the features (Isa::available); band() checked that the planes
        // hold rows + 3 rows of wq columns per channel, and V's size was checked by the caller.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { input_avx512(planes, b, tile_cols, t0, len, v) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { input_avx2(planes, b, tile_cols, t0, len, v) },
        _ => portable_input(planes, b, tile_cols, t0, len, v),
    }
}

/// Columns of a run of n tiles from column 2tx that lie inside the plane's rows (the last
/// tile of an odd width reads one past them: zero there, feeding only a cropped output).
fn readable(wq: usize, tx: usize, n: usize) -> usize {
    (wq - 2 * tx).min(2 * n + 2)
}

/// [`transform_input`] a tile at a time (CPUs without AVX2).
fn portable_input(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    v: &mut [f32],
) {
    let (cin, wq, plane) = (b.cin, b.wq, b.hq * b.wq);
    for c in 0..cin {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            let avail = readable(wq, tx, n);
            let at = c * plane + 2 * ty * wq + 2 * tx;
            for k in 0..n {
                let d: [[f32; 4]; 4] = std::array::from_fn(|r| {
                    std::array::from_fn(|a| {
                        if 2 * k + a < avail {
                            planes[at + r * wq + 2 * k + a]
                        } else {
                            0.0
                        }
                    })
                });
                let t: [[f32; 4]; 4] = std::array::from_fn(|a| {
                    let col = |r: usize| d[r][a];
                    [
                        col(0) - col(2),
                        col(1) + col(2),
                        col(2) - col(1),
                        col(1) - col(3),
                    ]
                });
                // t[a][i]: row i of B^T d at column a.
                for i in 0..4 {
                    let vals = [
                        t[0][i] - t[2][i],
                        t[1][i] + t[2][i],
                        t[2][i] - t[1][i],
                        t[1][i] - t[3][i],
                    ];
                    for (jj, val) in vals.into_iter().enumerate() {
                        v[((i * 4 + jj) * cin + c) * len + j + k] = val;
                    }
                }
            }
        }
    }
}

/// Lanes below `n` set.
#[cfg(target_arch = "x86_64")]
fn lanes(n: usize) -> u16 {
    if n >= 16 {
        !0
    } else {
        (1u16 << n) - 1
    }
}

/// [`transform_input`] 16 tiles at a time: per row, the run's even and odd columns (tile k
/// reads columns 2k, 2k + 1, 2k + 2, 2k + 3 of the run) from four masked loads and two
/// permutes each, then both combinations as whole-register operations.
/// Safety: AVX-512F; planes hold cin planes of hq x wq with rows + 3 <= hq, and v holds
/// 16 x cin x len floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn input_avx512(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (cin, wq, plane) = (b.cin, b.wq, b.hq * b.wq);
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let vp = v.as_mut_ptr();
    // A channel at a time, its runs in order: each plane row is read front to back (run by
    // run with the channels inside, the loads jumped between planes and waited on memory).
    for c in 0..cin {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            let avail = readable(wq, tx, n);
            let store = lanes(n);
            let masks = [0usize, 16, 2, 18].map(|q| lanes(avail.saturating_sub(q)));
            let at = planes.as_ptr().add(c * plane + 2 * ty * wq + 2 * tx);
            // x[r] = [E, O, E1, O1] of row r: columns 2k, 2k + 1, 2k + 2, 2k + 3.
            let mut x = [[_mm512_setzero_ps(); 4]; 4];
            for (r, xr) in x.iter_mut().enumerate() {
                // Masked-off lanes are not read: the loads stay inside the row's `avail` columns.
                let row = at.add(r * wq);
                let ld = |i: usize, q: usize| _mm512_maskz_loadu_ps(masks[i], row.wrapping_add(q));
                let (a0, a1, a2, a3) = (ld(0, 0), ld(1, 16), ld(2, 2), ld(3, 18));
                *xr = [
                    _mm512_permutex2var_ps(a0, even, a1),
                    _mm512_permutex2var_ps(a0, odd, a1),
                    _mm512_permutex2var_ps(a2, even, a3),
                    _mm512_permutex2var_ps(a2, odd, a3),
                ];
            }
            // t[i][a] = row i of B^T d at column a (a: E, O, E1, O1).
            let t: [[__m512; 4]; 4] = [
                std::array::from_fn(|a| _mm512_sub_ps(x[0][a], x[2][a])),
                std::array::from_fn(|a| _mm512_add_ps(x[1][a], x[2][a])),
                std::array::from_fn(|a| _mm512_sub_ps(x[2][a], x[1][a])),
                std::array::from_fn(|a| _mm512_sub_ps(x[1][a], x[3][a])),
            ];
            for (i, ti) in t.iter().enumerate() {
                let vals = [
                    _mm512_sub_ps(ti[0], ti[2]),
                    _mm512_add_ps(ti[1], ti[2]),
                    _mm512_sub_ps(ti[2], ti[1]),
                    _mm512_sub_ps(ti[1], ti[3]),
                ];
                for (jj, val) in vals.into_iter().enumerate() {
                    _mm512_mask_storeu_ps(vp.add(((i * 4 + jj) * cin + c) * len + j), store, val);
                }
            }
        }
    }
}

/// The block's outputs from M (16 x rows_m x len) for output channels m0..m0 + rows_m:
/// A^T m A with A^T = [[1, 1, 1, 0], [0, 1, -1, -1]] (rows, then columns), plus the bias,
/// ReLU when asked; outputs past the band's rows or width (odd sizes) are not written. Both
/// paths do the same operations in the same order.
#[allow(clippy::too_many_arguments)]
fn transform_output(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    assert!(
        m.len() == POINTS * rows_m * len && bias.len() == rows_m,
        "winograd: M has the wrong size"
    );
    output_on(
        Isa::best(),
        m,
        b,
        tile_cols,
        t0,
        len,
        (m0, rows_m),
        bias,
        relu,
    )
}

#[allow(clippy::too_many_arguments)]
fn output_on(
    isa: Isa,
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    match isa {
        // SAFETY: the CPU has the features (Isa::available), M's size was checked by the
        // caller; the writes stay inside the band's rows and width of channels m0..m0 + rows_m
        // of dst (the caller's contract).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { output_avx512(m, b, tile_cols, t0, len, (m0, rows_m), bias, relu) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { output_avx2(m, b, tile_cols, t0, len, (m0, rows_m), bias, relu) },
        _ => portable_output(m, b, tile_cols, t0, len, (m0, rows_m), bias, relu),
    }
}

/// The 2x2 outputs of one tile from its 16 points, bias added, ReLU when asked.
#[inline(always)]
fn tile_output(mm: impl Fn(usize) -> f32, bv: f32, relu: bool) -> [[f32; 2]; 2] {
    let s: [[f32; 4]; 2] = [
        std::array::from_fn(|a| mm(a) + mm(4 + a) + mm(8 + a)),
        std::array::from_fn(|a| mm(4 + a) - mm(8 + a) - mm(12 + a)),
    ];
    s.map(|r| {
        let y = [r[0] + r[1] + r[2] + bv, r[1] - r[2] - r[3] + bv];
        if relu {
            // 0 for NaN and for -0, as the AVX-512 path's max(y, 0) gives.
            y.map(|v| if v > 0.0 { v } else { 0.0 })
        } else {
            y
        }
    })
}

/// [`transform_output`] a tile at a time (CPUs without AVX2).
#[allow(clippy::too_many_arguments)]
fn portable_output(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    for (o, &bv) in bias.iter().enumerate() {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            for k in 0..n {
                let y = tile_output(|p| m[(p * rows_m + o) * len + j + k], bv, relu);
                for (dy, yr) in y.iter().enumerate() {
                    let oy = 2 * ty + dy;
                    let ox = 2 * (tx + k);
                    if oy >= b.rows {
                        break;
                    }
                    let row = ((m0 + o) * b.dst_rows + b.row_off + oy) * b.wout;
                    for (dx, &val) in yr.iter().enumerate().take(b.wout - ox) {
                        // SAFETY: output (oy, ox + dx) of channel m0 + o lies inside dst (the
                        // caller's band); only this task writes this tile's outputs.
                        unsafe { *b.dst.get().add(row + ox + dx) = val };
                    }
                }
            }
        }
    }
}

/// [`transform_output`] 16 tiles at a time: each output row's two columns per tile
/// interleaved by two permutes into 32 consecutive outputs, stored masked to the width.
/// Safety: AVX-512F; m holds 16 x rows_m x len floats, bias rows_m; dst as in [`Band`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn output_avx512(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    use std::arch::x86_64::*;
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let zero = _mm512_setzero_ps();
    let mp = m.as_ptr();
    // An output channel at a time, its runs in order (M and the output rows read and
    // written front to back).
    for (o, &bv) in bias.iter().enumerate() {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            let load = lanes(n);
            let cols = (b.wout - 2 * tx).min(2 * n);
            let (store_lo, store_hi) = (lanes(cols), lanes(cols.saturating_sub(16)));
            let mm: [__m512; POINTS] = std::array::from_fn(|p| {
                _mm512_maskz_loadu_ps(load, mp.add((p * rows_m + o) * len + j))
            });
            let s: [[__m512; 4]; 2] = [
                std::array::from_fn(|a| _mm512_add_ps(_mm512_add_ps(mm[a], mm[4 + a]), mm[8 + a])),
                std::array::from_fn(|a| {
                    _mm512_sub_ps(_mm512_sub_ps(mm[4 + a], mm[8 + a]), mm[12 + a])
                }),
            ];
            let bias_v = _mm512_set1_ps(bv);
            for (dy, r) in s.iter().enumerate() {
                let oy = 2 * ty + dy;
                if oy >= b.rows {
                    break;
                }
                let mut y0 = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(r[0], r[1]), r[2]), bias_v);
                let mut y1 = _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(r[1], r[2]), r[3]), bias_v);
                if relu {
                    // max(y, 0) gives +0 for NaN and -0 (the portable path likewise).
                    (y0, y1) = (_mm512_max_ps(y0, zero), _mm512_max_ps(y1, zero));
                }
                let at = b
                    .dst
                    .get()
                    .add(((m0 + o) * b.dst_rows + b.row_off + oy) * b.wout + 2 * tx);
                _mm512_mask_storeu_ps(at, store_lo, _mm512_permutex2var_ps(y0, lo, y1));
                _mm512_mask_storeu_ps(
                    at.wrapping_add(16),
                    store_hi,
                    _mm512_permutex2var_ps(y0, hi, y1),
                );
            }
        }
    }
}

/// [`transform_input`] 8 tiles at a time in AVX2 registers: per row, the even and odd
/// columns of 16 (from two loads, a shuffle and a lane permute each; partial ones at a
/// row's end through the stack), at the run's start and two columns on, then the same
/// combinations as the other paths.
/// Safety: AVX2; as [`input_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn input_avx2(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (cin, wq, plane) = (b.cin, b.wq, b.hq * b.wq);
    // Even and odd lanes of a:b (16 columns), each in column order.
    let split = |a: __m256, b: __m256| {
        let (e, o) = (
            _mm256_shuffle_ps::<0x88>(a, b),
            _mm256_shuffle_ps::<0xDD>(a, b),
        );
        (
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(e))),
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(o))),
        )
    };
    let vp = v.as_mut_ptr();
    for c in 0..cin {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            for k0 in (0..n).step_by(8) {
                let n8 = 8.min(n - k0);
                let avail = readable(wq, tx + k0, n8);
                let at = planes.as_ptr().add(c * plane + 2 * ty * wq + 2 * (tx + k0));
                let mut x = [[_mm256_setzero_ps(); 4]; 4];
                for (r, xr) in x.iter_mut().enumerate() {
                    // Only the row's `avail` columns are read (zero past them).
                    let row = at.add(r * wq);
                    let ld = |q: usize| load_first8(row.wrapping_add(q), avail.saturating_sub(q));
                    let ((e, o), (e1, o1)) = (split(ld(0), ld(8)), split(ld(2), ld(10)));
                    *xr = [e, o, e1, o1];
                }
                let t: [[__m256; 4]; 4] = [
                    std::array::from_fn(|a| _mm256_sub_ps(x[0][a], x[2][a])),
                    std::array::from_fn(|a| _mm256_add_ps(x[1][a], x[2][a])),
                    std::array::from_fn(|a| _mm256_sub_ps(x[2][a], x[1][a])),
                    std::array::from_fn(|a| _mm256_sub_ps(x[1][a], x[3][a])),
                ];
                for (i, ti) in t.iter().enumerate() {
                    let vals = [
                        _mm256_sub_ps(ti[0], ti[2]),
                        _mm256_add_ps(ti[1], ti[2]),
                        _mm256_sub_ps(ti[2], ti[1]),
                        _mm256_sub_ps(ti[1], ti[3]),
                    ];
                    for (jj, val) in vals.into_iter().enumerate() {
                        let d = vp.add(((i * 4 + jj) * cin + c) * len + j + k0);
                        store_first8(d, n8, val);
                    }
                }
            }
        }
    }
}

/// [`transform_output`] 8 tiles at a time in AVX2 registers: each output row's two columns
/// per tile interleaved (unpack, then a lane permute) into 16 consecutive outputs, stored
/// up to the width. Safety: AVX2; as [`output_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn output_avx2(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    t0: usize,
    len: usize,
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    use std::arch::x86_64::*;
    let zero = _mm256_setzero_ps();
    let mp = m.as_ptr();
    for (o, &bv) in bias.iter().enumerate() {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            for k0 in (0..n).step_by(8) {
                let n8 = 8.min(n - k0);
                let cols = (b.wout - 2 * (tx + k0)).min(2 * n8);
                let mm: [__m256; POINTS] = std::array::from_fn(|p| {
                    load_first8(mp.add((p * rows_m + o) * len + j + k0), n8)
                });
                let s: [[__m256; 4]; 2] = [
                    std::array::from_fn(|a| {
                        _mm256_add_ps(_mm256_add_ps(mm[a], mm[4 + a]), mm[8 + a])
                    }),
                    std::array::from_fn(|a| {
                        _mm256_sub_ps(_mm256_sub_ps(mm[4 + a], mm[8 + a]), mm[12 + a])
                    }),
                ];
                let bias_v = _mm256_set1_ps(bv);
                for (dy, r) in s.iter().enumerate() {
                    let oy = 2 * ty + dy;
                    if oy >= b.rows {
                        break;
                    }
                    let mut y0 =
                        _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(r[0], r[1]), r[2]), bias_v);
                    let mut y1 =
                        _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(r[1], r[2]), r[3]), bias_v);
                    if relu {
                        // max(y, 0) gives +0 for NaN and -0 (the portable path likewise).
                        (y0, y1) = (_mm256_max_ps(y0, zero), _mm256_max_ps(y1, zero));
                    }
                    let (ul, uh) = (_mm256_unpacklo_ps(y0, y1), _mm256_unpackhi_ps(y0, y1));
                    let at = b
                        .dst
                        .get()
                        .add(((m0 + o) * b.dst_rows + b.row_off + oy) * b.wout + 2 * (tx + k0));
                    let (lo, hi) = (
                        _mm256_permute2f128_ps::<0x20>(ul, uh),
                        _mm256_permute2f128_ps::<0x31>(ul, uh),
                    );
                    store_first8(at, cols, lo);
                    if cols > 8 {
                        store_first8(at.add(8), cols - 8, hi);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::values;

    /// Each vector path this CPU has against the portable transforms (the convolution
    /// tests run whichever this CPU takes), bit for bit: runs of 1-16 tiles, odd widths (the
    /// last tile's column past the row), blocks starting mid-row, output channel parts, with
    /// and without ReLU.
    #[test]
    fn transform_paths_agree() {
        // (cin, rows, wout, t0, len, rows_m, m0)
        for (i, &(cin, rows, wout, t0, len, rows_m, m0)) in [
            (3, 6, 37, 0, 57, 5, 0),
            (2, 5, 9, 3, 12, 4, 2),
            (1, 2, 1, 0, 1, 1, 0),
            (4, 8, 40, 17, 60, 3, 1),
            (2, 4, 15, 1, 20, 2, 0),
        ]
        .iter()
        .enumerate()
        {
            let (hq, wq) = (rows + 3, wout + 2);
            let planes = values(cin * hq * wq, 10 + i as u64);
            let cout = m0 + rows_m;
            let tile_cols = wout.div_ceil(2);
            let len = len.min(rows.div_ceil(2) * tile_cols - t0);
            let m = values(POINTS * rows_m * len, 20 + i as u64);
            let bias = values(rows_m, 30 + i as u64);
            for relu in [false, true] {
                let run = |isa: Isa| {
                    let mut out = vec![f32::NAN; cout * rows * wout];
                    let mut v = vec![0f32; POINTS * cin * len];
                    let b = Band {
                        cin,
                        hq,
                        wq,
                        rows,
                        wout,
                        dst: SendPtr(out.as_mut_ptr()),
                        dst_rows: rows,
                        row_off: 0,
                    };
                    input_on(isa, &planes, &b, tile_cols, t0, len, &mut v);
                    output_on(isa, &m, &b, tile_cols, t0, len, (m0, rows_m), &bias, relu);
                    (v, out)
                };
                let (v0, out0) = run(Isa::Portable);
                // Only the block's tiles were written, and all of them.
                let written = out0.iter().filter(|v| !v.is_nan()).count();
                let tiles: usize = (t0..t0 + len)
                    .map(|t| {
                        (2.min(rows - 2 * (t / tile_cols))) * (2.min(wout - 2 * (t % tile_cols)))
                    })
                    .sum();
                assert_eq!(written, tiles * rows_m, "case {i}");
                for isa in Isa::available() {
                    let (v1, out1) = run(isa);
                    assert_eq!(v0, v1, "{isa:?} input transform, case {i}");
                    let same = out0
                        .iter()
                        .zip(&out1)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{isa:?} output transform, case {i}, relu {relu}");
                }
            }
        }
    }
}
