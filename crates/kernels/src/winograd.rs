//! Winograd F(4x4, 3x3) for the f32 3x3 stride-1 convolutions (Lavin and Gray, "Fast
//! Algorithms for Convolutional Neural Networks", 2016). Each 4x4 block of outputs (a tile)
//! is A^T [(G g G^T) . (B^T d B)] A of the 6x6 input patch d under it, `.` elementwise, so
//! the sums over input channels become 36 GEMMs (one per point of the transformed tile)
//! over a sixteenth of the pixels: 36 / 144 of the multiplications of the nine per-tap
//! GEMMs (F(2x2, 3x3) does 16 / 36, so its GEMMs are 1.78x these). The interpolation points
//! are 0, +-1, +-2 and infinity; the result differs from the per-tap GEMMs by rounding only
//! (tested within 5e-5 of the output's scale, about ten times F(2x2)'s error).
//!
//! kernels::conv_taps_io fills a band's zero-padded input planes; [`band`] splits the band's
//! tiles into blocks, one task per block (and part of the output channels on small maps):
//! the block's patches transformed into V (36 x Cin x tiles), the 36 GEMMs against the
//! layer's transformed weights U (36 x Cout x Cin, made once) into M (36 x Cout x tiles),
//! M transformed back into the tiles' outputs, bias added, ReLU when asked.

use super::matmul::{matmul, MatRef, Parallelism};
use rayon::prelude::*;

use super::common::{output_channel_part, SendPtr, GEMM_TILE};
use super::fastmath::Isa;
#[cfg(target_arch = "x86_64")]
use super::fastmath::{load_first8, store_first8};

/// Output rows and columns of a tile.
pub(super) const TILE: usize = 4;
/// Input rows and columns a tile reads (TILE + 2).
const PATCH: usize = TILE + 2;
/// Points of a transformed tile (6 x 6).
pub(super) const POINTS: usize = PATCH * PATCH;
/// Tiles the transforms handle at once (one AVX2 register of lanes).
const LANES: usize = 8;
/// Floats of V and M a task aims at: one core's L2 (2 MB on the Xeon, 512 KB on Zen 3),
/// within 64K-512K floats. Many tiles make long GEMMs, whose packed weights are reused over more
/// columns; too many spill the task's buffers out of cache (on Zen 3, 2 MB tasks ran the
/// 96 -> 64 3x3 convolution at 128x192 8-15 % slower than 512 KB ones; a quarter of L2 was
/// slower again).
fn task_floats() -> usize {
    (super::fastmath::l2_cache_bytes() / std::mem::size_of::<f32>()).clamp(64 << 10, 512 << 10)
}
/// Whether a 3x3 stride-1 convolution of `cin` -> `cout` channels is worth the transforms
/// (else the direct loops or the per-tap GEMMs): the GEMMs' work grows with cin x cout, the
/// transforms' with cin + cout, so the test is on their ratio, the channels' harmonic mean
/// 2 cin cout / (cin + cout), at least 20. Measured against the other paths (scratch timings
/// on the built-in model's shapes, one Zen 1 EPYC, 1 and 2 threads, medians of 6 taking
/// turns): Winograd 0.54-0.70x at 32 -> 32 and 48 -> 31, 0.34-0.88x at 24 -> 24, 0.77-0.89x
/// at 48 -> 16; at 16 -> 16 a tie once the layer's weights are cached (0.96-1.10x from
/// 128x192 to 512x768) and slower at 8 -> 16 (1.2-1.4x), which stay with the direct loops.
/// kernels::conv_path tries this first.
pub(super) fn worth_it(cin: usize, cout: usize) -> bool {
    2 * cin * cout >= 20 * (cin + cout)
}

/// Plane rows a band of `rows` output rows reads: its whole tiles' patches.
pub(super) fn plane_rows(rows: usize) -> usize {
    rows.next_multiple_of(TILE) + 2
}

/// B^T x of a 6-vector (B^T = [[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1,
/// 0], [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]]), in `add`, `sub` and
/// `fma(k, x, y)` = k x + y rounded once: every path runs these same operations, so they
/// agree bit for bit.
macro_rules! input_1d {
    ($x:expr, $add:ident, $sub:ident, $fma:ident) => {{
        let x: [_; 6] = $x;
        let (s, d) = ($sub(x[4], x[2]), $sub(x[3], x[1]));
        [
            $fma(4.0, x[0], $fma(-5.0, x[2], x[4])),
            $fma(-4.0, $add(x[1], x[2]), $add(x[3], x[4])),
            $fma(4.0, $sub(x[1], x[2]), $sub(x[4], x[3])),
            $fma(2.0, d, s),
            $fma(-2.0, d, s),
            $fma(4.0, x[1], $fma(-5.0, x[3], x[5])),
        ]
    }};
}

/// A^T m of a 6-vector (A^T = [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0],
/// [0, 1, -1, 8, -8, 1]]), as [`input_1d`].
macro_rules! output_1d {
    ($m:expr, $add:ident, $sub:ident, $fma:ident) => {{
        let m: [_; 6] = $m;
        let (a, b) = ($add(m[1], m[2]), $sub(m[1], m[2]));
        let (c, e) = ($add(m[3], m[4]), $sub(m[3], m[4]));
        [
            $add($add(m[0], a), c),
            $fma(2.0, e, b),
            $fma(4.0, c, a),
            $add($fma(8.0, e, b), m[5]),
        ]
    }};
}

fn add(x: f32, y: f32) -> f32 {
    x + y
}
fn sub(x: f32, y: f32) -> f32 {
    x - y
}
fn fma(k: f32, x: f32, y: f32) -> f32 {
    k.mul_add(x, y)
}

/// A layer's 3x3 weights transformed, U = G g G^T per (output, input) channel pair, point
/// major: point p's Cout x Cin matrix, row-major, at p * Cout * Cin.
pub struct WinogradWeights {
    shape: (usize, usize, usize, usize),
    values: Vec<f32>,
}

/// G of F(4x4, 3x3): the 6x3 matrix taking a 3-tap kernel to the 6 points.
const G: [[f64; 3]; PATCH] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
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
                let (gi, gj) = (G[p / PATCH], G[p % PATCH]);
                for (oc, v) in u.iter_mut().enumerate() {
                    let g = &raw[oc * 9..oc * 9 + 9];
                    // In f64, rounded once: the 1/6 and 1/24 are not exact in f32.
                    let mut acc = 0f64;
                    for a in 0..3 {
                        let row: f64 = (0..3).map(|b| gj[b] * g[a * 3 + b] as f64).sum();
                        acc += gi[a] * row;
                    }
                    *v = acc as f32;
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
    /// rows r..r+3 and columns c..c+3; hq is at least [`plane_rows`] of `rows`).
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

/// Convolves one band: `u` the layer's transformed weights (36 x Cout x Cin), `bias` (Cout).
pub(super) fn band(planes: &[f32], b: &Band, u: &[f32], bias: &[f32], relu: bool) {
    let (cin, cout) = (b.cin, bias.len());
    assert!(
        planes.len() >= cin * b.hq * b.wq && u.len() == POINTS * cout * cin,
        "winograd::band: planes or weights too short"
    );
    assert!(
        plane_rows(b.rows) <= b.hq && b.wout + 2 <= b.wq,
        "winograd::band: planes of {}x{} do not hold {}x{} outputs",
        b.hq,
        b.wq,
        b.rows,
        b.wout
    );
    let tile_cols = b.wout.div_ceil(TILE);
    let tiles = b.rows.div_ceil(TILE) * tile_cols;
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
            // V and M hold whole runs of LANES columns (the last block's spare ones unused):
            // the GEMMs then never take the one-column path, whose sums round differently,
            // so an output does not depend on the block or band its tile fell in.
            let ld = len.next_multiple_of(LANES);
            buf.resize(POINTS * (cin + rows_m) * ld, 0.0);
            let (v, m) = buf.split_at_mut(POINTS * cin * ld);
            transform_input(planes, b, tile_cols, (t0, len, ld), v);
            for p in 0..POINTS {
                let lhs = u[(p * cout + m0) * cin..].as_ptr();
                let rhs = v[p * cin * ld..].as_ptr();
                let dst = m[p * rows_m * ld..].as_mut_ptr();
                // SAFETY: dst is this task's rows_m x ld part of M, lhs a row-major rows_m x cin
                // matrix inside U (rows m0..), rhs the cin x ld matrix of point p inside V.
                unsafe {
                    matmul(
                        (rows_m, ld, cin),
                        dst,
                        ld,
                        false,
                        MatRef::rows(lhs, cin),
                        MatRef::rows(rhs, ld),
                        Parallelism::None,
                    );
                }
            }
            transform_output(
                m,
                b,
                tile_cols,
                (t0, len, ld),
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

/// Columns of a run of n tiles from column 4tx that lie inside the plane's rows (the last
/// tile of a width that is not a multiple of 4 reads past them: zero there, feeding only
/// cropped outputs).
fn readable(wq: usize, tx: usize, n: usize) -> usize {
    (wq - TILE * tx).min(TILE * n + 2)
}

/// V (36 x Cin x ld) of the block's tiles t0..t0 + len (ld >= len columns, the spare ones
/// left as they are): B^T d B of each channel's 6x6 patch, the rows' combination first
/// ([`input_1d`] down each column), then the columns'. Both paths do the same operations in
/// the same order (equal bit for bit, tested).
fn transform_input(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    v: &mut [f32],
) {
    assert!(
        v.len() == POINTS * b.cin * ld,
        "winograd: V has the wrong size"
    );
    input_on(Isa::best(), planes, b, tile_cols, (t0, len, ld), v)
}

fn input_on(
    isa: Isa,
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    v: &mut [f32],
) {
    match isa {
        // SAFETY: the CPU has AVX2 and FMA (Isa::available: AVX-512 implies them); band()
        // checked that the planes hold plane_rows(rows) rows of wq columns per channel, and
        // V's size was checked by the caller.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx2 => unsafe { input_avx2(planes, b, tile_cols, (t0, len, ld), v) },
        _ => portable_input(planes, b, tile_cols, (t0, len, ld), v),
    }
}

/// The 36 points of one patch (`d[r][a]`: row r, column a).
#[inline(always)]
fn tile_input(d: [[f32; PATCH]; PATCH]) -> [[f32; PATCH]; PATCH] {
    let cols: [[f32; PATCH]; PATCH] =
        std::array::from_fn(|a| input_1d!(std::array::from_fn(|r| d[r][a]), add, sub, fma));
    // cols[a][i]: row i of B^T d at column a.
    std::array::from_fn(|i| input_1d!(std::array::from_fn(|a| cols[a][i]), add, sub, fma))
}

/// [`transform_input`] a tile at a time (CPUs without AVX2).
fn portable_input(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    v: &mut [f32],
) {
    let (cin, wq, plane) = (b.cin, b.wq, b.hq * b.wq);
    for c in 0..cin {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            let avail = readable(wq, tx, n);
            let at = c * plane + TILE * (ty * wq + tx);
            for k in 0..n {
                let d = std::array::from_fn(|r| {
                    std::array::from_fn(|a| {
                        let col = TILE * k + a;
                        if col < avail {
                            planes[at + r * wq + col]
                        } else {
                            0.0
                        }
                    })
                });
                for (i, row) in tile_input(d).iter().enumerate() {
                    for (jj, &val) in row.iter().enumerate() {
                        v[((i * PATCH + jj) * cin + c) * ld + j + k] = val;
                    }
                }
            }
        }
    }
}

/// Columns a run of 8 tiles loads: nine quads of 4, the last for the eighth tile's two
/// columns past its quad.
#[cfg(target_arch = "x86_64")]
const RUN_COLS: usize = TILE * (LANES + 1);

/// [`transform_input`] 8 tiles at a time in AVX2 registers: per patch row, quads of four
/// columns, tile k's and tile k + 4's in one register, transposed (within each 128-bit
/// lane) into columns a = 0..3 of the 8 tiles; columns 4 and 5 come from the quads one
/// tile on. A run whose quads reach past the plane's row is read through a zero-padded copy
/// on the stack. Then the same combinations as the portable path.
/// Safety: AVX2 and FMA; planes hold cin planes of hq x wq with plane_rows(rows) <= hq, and
/// v holds 36 x cin x len floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn input_avx2(
    planes: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (cin, wq, plane) = (b.cin, b.wq, b.hq * b.wq);
    let add = |x: __m256, y: __m256| _mm256_add_ps(x, y);
    let sub = |x: __m256, y: __m256| _mm256_sub_ps(x, y);
    let fma = |k: f32, x: __m256, y: __m256| _mm256_fmadd_ps(_mm256_set1_ps(k), x, y);
    let vp = v.as_mut_ptr();
    let mut edge = [0f32; PATCH * RUN_COLS];
    for c in 0..cin {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            let at = planes.as_ptr().add(c * plane + TILE * (ty * wq + tx));
            let (src, stride) = if wq - TILE * tx >= RUN_COLS {
                (at, wq)
            } else {
                // Only the row's readable columns are read (zero past them).
                let avail = readable(wq, tx, n);
                for (r, row) in edge.chunks_exact_mut(RUN_COLS).enumerate() {
                    std::ptr::copy_nonoverlapping(at.add(r * wq), row.as_mut_ptr(), avail);
                    row[avail..].fill(0.0);
                }
                (edge.as_ptr(), RUN_COLS)
            };
            // x[r][a]: column a of patch row r, lane k = tile k.
            let mut x = [[_mm256_setzero_ps(); PATCH]; PATCH];
            for (r, xr) in x.iter_mut().enumerate() {
                let row = src.add(r * stride);
                let pair = |k: usize| {
                    _mm256_set_m128(
                        _mm_loadu_ps(row.add(TILE * (k + 4))),
                        _mm_loadu_ps(row.add(TILE * k)),
                    )
                };
                let [a0, a1, a2, a3] = transpose4(pair(0), pair(1), pair(2), pair(3));
                let [a4, a5, _, _] = transpose4(pair(1), pair(2), pair(3), pair(4));
                *xr = [a0, a1, a2, a3, a4, a5];
            }
            let cols: [[__m256; PATCH]; PATCH] =
                std::array::from_fn(|a| input_1d!(std::array::from_fn(|r| x[r][a]), add, sub, fma));
            for i in 0..PATCH {
                let vals = input_1d!(std::array::from_fn(|a| cols[a][i]), add, sub, fma);
                for (jj, val) in vals.into_iter().enumerate() {
                    store_first8(vp.add(((i * PATCH + jj) * cin + c) * ld + j), n, val);
                }
            }
        }
    }
}

/// The 4x4 transpose within each 128-bit lane: lane half h of output q holds element q of
/// lane half h of r0..r3.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn transpose4(
    r0: std::arch::x86_64::__m256,
    r1: std::arch::x86_64::__m256,
    r2: std::arch::x86_64::__m256,
    r3: std::arch::x86_64::__m256,
) -> [std::arch::x86_64::__m256; 4] {
    use std::arch::x86_64::*;
    let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
    let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
    [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ]
}

/// The block's outputs from M (36 x rows_m x ld, its first len columns) for output channels
/// m0..m0 + rows_m: A^T m A ([`output_1d`] down each column, then along each row), plus the
/// bias, ReLU when asked; outputs past the band's rows or width are not written. Both paths
/// do the same operations in the same order.
#[allow(clippy::too_many_arguments)]
fn transform_output(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    assert!(
        m.len() == POINTS * rows_m * ld && bias.len() == rows_m,
        "winograd: M has the wrong size"
    );
    output_on(
        Isa::best(),
        m,
        b,
        tile_cols,
        (t0, len, ld),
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
    (t0, len, ld): (usize, usize, usize),
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    match isa {
        // SAFETY: the CPU has AVX2 and FMA (Isa::available), M's size was checked by the
        // caller; the writes stay inside the band's rows and width of channels m0..m0 + rows_m
        // of dst (the caller's contract).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx2 => unsafe {
            output_avx2(m, b, tile_cols, (t0, len, ld), (m0, rows_m), bias, relu)
        },
        _ => portable_output(m, b, tile_cols, (t0, len, ld), (m0, rows_m), bias, relu),
    }
}

/// ReLU as max(y, 0): 0 for NaN and for -0, as AVX2's max(y, 0) gives.
#[inline(always)]
fn relu_scalar(y: f32) -> f32 {
    if y > 0.0 {
        y
    } else {
        0.0
    }
}

/// The 4x4 outputs of one tile from its 36 points (`m[i][a]`: row i, column a), before
/// the bias.
#[inline(always)]
fn tile_output(m: [[f32; PATCH]; PATCH]) -> [[f32; TILE]; TILE] {
    let cols: [[f32; TILE]; PATCH] =
        std::array::from_fn(|a| output_1d!(std::array::from_fn(|i| m[i][a]), add, sub, fma));
    // cols[a][dy]: row dy of A^T m at column a.
    std::array::from_fn(|dy| output_1d!(std::array::from_fn(|a| cols[a][dy]), add, sub, fma))
}

/// [`transform_output`] a tile at a time (CPUs without AVX2).
#[allow(clippy::too_many_arguments)]
fn portable_output(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    for (o, &bv) in bias.iter().enumerate() {
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            for k in 0..n {
                let y = tile_output(std::array::from_fn(|i| {
                    std::array::from_fn(|a| m[((i * PATCH + a) * rows_m + o) * ld + j + k])
                }));
                let ox = TILE * (tx + k);
                for (dy, y) in y.iter().enumerate() {
                    let oy = TILE * ty + dy;
                    if oy >= b.rows {
                        break;
                    }
                    let row = ((m0 + o) * b.dst_rows + b.row_off + oy) * b.wout;
                    for (dx, &val) in y.iter().enumerate().take(b.wout - ox) {
                        let val = val + bv;
                        let val = if relu { relu_scalar(val) } else { val };
                        // SAFETY: output (oy, ox + dx) of channel m0 + o lies inside dst (the
                        // caller's band); only this task writes this tile's outputs.
                        unsafe { *b.dst.get().add(row + ox + dx) = val };
                    }
                }
            }
        }
    }
}

/// [`transform_output`] 8 tiles at a time in AVX2 registers: each output row's four columns
/// per tile transposed back (within each 128-bit lane) into quads, tile k's and tile k + 4's
/// in one register, stored whole or, at a row's end, through the stack up to the width.
/// Safety: AVX2 and FMA; m holds 36 x rows_m x len floats, bias rows_m; dst as in [`Band`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn output_avx2(
    m: &[f32],
    b: &Band,
    tile_cols: usize,
    (t0, len, ld): (usize, usize, usize),
    (m0, rows_m): (usize, usize),
    bias: &[f32],
    relu: bool,
) {
    use std::arch::x86_64::*;
    let add = |x: __m256, y: __m256| _mm256_add_ps(x, y);
    let sub = |x: __m256, y: __m256| _mm256_sub_ps(x, y);
    let fma = |k: f32, x: __m256, y: __m256| _mm256_fmadd_ps(_mm256_set1_ps(k), x, y);
    let zero = _mm256_setzero_ps();
    let mp = m.as_ptr();
    for (o, &bv) in bias.iter().enumerate() {
        let bias_v = _mm256_set1_ps(bv);
        for (j, ty, tx, n) in runs(tile_cols, t0, len) {
            let cols_out = (b.wout - TILE * tx).min(TILE * n);
            let mm = |i: usize, a: usize| {
                load_first8(mp.add(((i * PATCH + a) * rows_m + o) * ld + j), n)
            };
            let cols: [[__m256; TILE]; PATCH] = std::array::from_fn(|a| {
                output_1d!(std::array::from_fn(|i| mm(i, a)), add, sub, fma)
            });
            for dy in 0..TILE {
                let oy = TILE * ty + dy;
                if oy >= b.rows {
                    break;
                }
                let y = output_1d!(std::array::from_fn(|a| cols[a][dy]), add, sub, fma);
                let y = y.map(|v| {
                    let v = _mm256_add_ps(v, bias_v);
                    if relu {
                        _mm256_max_ps(v, zero)
                    } else {
                        v
                    }
                });
                let quads = transpose4(y[0], y[1], y[2], y[3]);
                let at = b
                    .dst
                    .get()
                    .add(((m0 + o) * b.dst_rows + b.row_off + oy) * b.wout + TILE * tx);
                let store = |dst: *mut f32| {
                    for (k, q) in quads.iter().enumerate() {
                        _mm_storeu_ps(dst.add(TILE * k), _mm256_castps256_ps128(*q));
                        _mm_storeu_ps(dst.add(TILE * (k + 4)), _mm256_extractf128_ps::<1>(*q));
                    }
                };
                if cols_out == TILE * LANES {
                    store(at);
                } else {
                    let mut row = [0f32; TILE * LANES];
                    store(row.as_mut_ptr());
                    std::ptr::copy_nonoverlapping(row.as_ptr(), at, cols_out);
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
    /// tests run whichever this CPU takes), bit for bit: runs of 1-8 tiles, widths that are
    /// not multiples of 4 (the last tile's columns past the row), runs at the plane's right
    /// edge and inside it, blocks starting mid-row, output channel parts, with and without
    /// ReLU.
    #[test]
    fn transform_paths_agree() {
        // (cin, rows, wout, t0, len, rows_m, m0)
        for (i, &(cin, rows, wout, t0, len, rows_m, m0)) in [
            (3, 6, 37, 0, 57, 5, 0),
            (2, 5, 9, 3, 12, 4, 2),
            (1, 2, 1, 0, 1, 1, 0),
            (4, 8, 40, 17, 60, 3, 1),
            (2, 4, 15, 1, 20, 2, 0),
            (2, 9, 70, 2, 80, 2, 0),
            (1, 4, 34, 0, 9, 1, 0),
        ]
        .iter()
        .enumerate()
        {
            let (hq, wq) = (plane_rows(rows), wout + 2);
            let planes = values(cin * hq * wq, 10 + i as u64);
            let cout = m0 + rows_m;
            let tile_cols = wout.div_ceil(TILE);
            let len = len.min(rows.div_ceil(TILE) * tile_cols - t0);
            let ld = len.next_multiple_of(LANES);
            let m = values(POINTS * rows_m * ld, 20 + i as u64);
            let bias = values(rows_m, 30 + i as u64);
            for relu in [false, true] {
                let run = |isa: Isa| {
                    let mut out = vec![f32::NAN; cout * rows * wout];
                    let mut v = vec![0f32; POINTS * cin * ld];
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
                    input_on(isa, &planes, &b, tile_cols, (t0, len, ld), &mut v);
                    output_on(
                        isa,
                        &m,
                        &b,
                        tile_cols,
                        (t0, len, ld),
                        (m0, rows_m),
                        &bias,
                        relu,
                    );
                    (v, out)
                };
                let (v0, out0) = run(Isa::Portable);
                // Only the block's tiles were written, and all of them.
                let written = out0.iter().filter(|v| !v.is_nan()).count();
                let tiles: usize = (t0..t0 + len)
                    .map(|t| {
                        TILE.min(rows - TILE * (t / tile_cols))
                            * TILE.min(wout - TILE * (t % tile_cols))
                    })
                    .sum();
                assert_eq!(written, tiles * rows_m, "case {i}");
                for isa in Isa::available() {
                    let (v1, out1) = run(isa);
                    let same_v = v0.iter().zip(&v1).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same_v, "{isa:?} input transform, case {i}");
                    let same = out0
                        .iter()
                        .zip(&out1)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{isa:?} output transform, case {i}, relu {relu}");
                }
            }
        }
    }

    /// One tile through the transforms and the pointwise product equals the 3x3
    /// correlation of its 6x6 patch (the matrices are F(4x4, 3x3)'s), within f32 rounding.
    #[test]
    fn one_tile_is_the_correlation() {
        let d = values(POINTS, 3);
        let g = values(9, 4);
        let u = WinogradWeights::new(&g, (1, 1, 3, 3)).into_values();
        let v = tile_input(std::array::from_fn(|r| {
            std::array::from_fn(|a| d[r * PATCH + a])
        }));
        let y = tile_output(std::array::from_fn(|i| {
            std::array::from_fn(|a| u[i * PATCH + a] * v[i][a])
        }));
        for (dy, y) in y.iter().enumerate() {
            for (dx, &got) in y.iter().enumerate() {
                let want: f32 = (0..9)
                    .map(|t| g[t] * d[(dy + t / 3) * PATCH + dx + t % 3])
                    .sum();
                assert!((got - want).abs() <= 1e-5, "({dy}, {dx}): {got} vs {want}");
            }
        }
    }
}
