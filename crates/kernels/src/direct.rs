//! Convolutions with few output channels (the small models' trunks, the heads), taps
//! accumulated in registers instead of GEMMs whose 64-row tiles would be mostly padding.
//!
//! Stride 1 ([`conv`]): each output row is computed straight from the unpadded input,
//! 8 output channels x one vector of columns in registers (AVX2: up to 6 channels x two
//! vectors), every tap a load of the input row at the tap's shift (at the image's edges
//! and the row's end masked in AVX-512, read through a zero-padded copy of the edge strip's
//! rows in AVX2, so the padding is never materialised as whole planes) and one FMA per
//! output channel; the accumulators start at the bias and are written once, ReLU applied,
//! to the output row. Through padded planes the
//! full-resolution 8-24-channel convolutions spent about three quarters of their time
//! copying (the padded input, the crop of the wide rows, the in-place bands).
//!
//! Strided ([`taps_over_planes`]): the same accumulation over the phase planes of
//! `kernels::conv_taps_io`, where each tap's input is contiguous.
//!
//! Each has AVX-512, AVX2+FMA and portable loops; the tests compare them with candle's
//! conv2d.

use super::fastmath::Isa;
#[cfg(target_arch = "x86_64")]
use super::fastmath::{load_first8, store_first8};
use rayon::prelude::*;

/// Output channels each pass keeps in registers.
pub(super) const CHANNELS: usize = 8;
/// Widest kernel [`conv`] takes (its per-tap edge masks live on the stack).
pub(super) const MAX_KERNEL_WIDTH: usize = 16;
/// Multiply-adds a task aims at (about 50 us): rows of small maps are grouped.
const TASK_FMAS: usize = 1 << 18;

/// Weights (cout, k) regrouped: per block of CHANNELS output channels, k rows of CHANNELS
/// values (zero past cout), so one pass broadcasts each tap's weights from one place.
pub(super) fn pack(weights: &[f32], cout: usize, k: usize) -> Vec<f32> {
    let blocks = cout.div_ceil(CHANNELS);
    let mut packed = vec![0f32; blocks * k * CHANNELS];
    for o in 0..cout {
        let (blk, lane) = (o / CHANNELS, o % CHANNELS);
        for (i, &v) in weights[o * k..(o + 1) * k].iter().enumerate() {
            packed[(blk * k + i) * CHANNELS + lane] = v;
        }
    }
    packed
}

/// One stride-1 convolution of an image of `cin` x `h` x `w` floats with `cout` x `cin` x
/// `kh` x `kw` weights (packed by [`pack`]), padding `pad` on every side.
#[derive(Clone, Copy)]
struct Geometry {
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    kh: usize,
    kw: usize,
    pad: usize,
    hout: usize,
    wout: usize,
}

impl Geometry {
    /// Rows ky of the kernel whose input row y + ky - pad lies in the image, for output row y.
    fn tap_rows(&self, y: usize) -> std::ops::Range<usize> {
        self.pad.saturating_sub(y)..self.kh.min((self.h + self.pad).saturating_sub(y))
    }

    /// Lanes lo..hi of a strip of `lanes` output columns from x0 whose input column under
    /// tap kx lies in the image, and within the strip's `width` columns.
    fn valid_lanes(&self, x0: usize, kx: usize, width: usize) -> (usize, usize) {
        let lo = self.pad.saturating_sub(x0 + kx).min(width);
        let hi = width
            .min((self.w + self.pad).saturating_sub(x0 + kx))
            .max(lo);
        (lo, hi)
    }

    /// Whether a strip from x0 of `lanes` columns reads only inside the image under every tap.
    fn interior(&self, x0: usize, lanes: usize) -> bool {
        x0 >= self.pad && x0 + lanes + self.kw - 1 <= self.w + self.pad && x0 + lanes <= self.wout
    }
}

/// Where a band of output rows goes: row y of channel o at `at + o * channel_stride + (y -
/// first_row) * wout`.
#[derive(Clone, Copy)]
struct Rows {
    at: super::common::SendPtr,
    channel_stride: usize,
    first_row: usize,
}

impl Rows {
    /// Where output row y of `channel` starts (rows of `wout` floats).
    /// Safety: the channel and row lie inside the buffer `at` points to.
    unsafe fn row(&self, channel: usize, y: usize, wout: usize) -> *mut f32 {
        // SAFETY: the caller's contract.
        unsafe {
            self.at
                .get()
                .add(channel * self.channel_stride + (y - self.first_row) * wout)
        }
    }
}

/// Whether [`conv`] takes a stride-1 convolution of this kernel width (any padding: taps
/// that fall wholly in the padding add nothing).
pub(super) fn covers(kw: usize) -> bool {
    kw <= MAX_KERNEL_WIDTH
}

/// conv2d, stride 1, padding `pad`, of `io` (n x cin x h x w) with weights (cout, cin, kh,
/// kw) as stored and `bias`, ReLU when `relu`. Fresh: returns the output; in place
/// (cout == cin and the output the input's size): each band of rows (about `band_floats`
/// of output) is computed into one of two band buffers and written over the input once
/// the next band, which reads its last `pad` input rows, is done; returns an empty Vec.
#[allow(clippy::too_many_arguments)]
pub(super) fn conv(
    io: super::common::Io,
    raw_weights: &[f32],
    bias: &[f32],
    dims: (usize, usize, usize, usize),
    kernel: (usize, usize, usize),
    pad: usize,
    relu: bool,
    band_floats: usize,
) -> Vec<f32> {
    conv_on(
        Isa::best(),
        io,
        raw_weights,
        bias,
        dims,
        kernel,
        pad,
        relu,
        band_floats,
    )
}

#[allow(clippy::too_many_arguments)]
fn conv_on(
    isa: Isa,
    io: super::common::Io,
    raw_weights: &[f32],
    bias: &[f32],
    (n, cin, h, w): (usize, usize, usize, usize),
    (cout, kh, kw): (usize, usize, usize),
    pad: usize,
    relu: bool,
    band_floats: usize,
) -> Vec<f32> {
    assert!(
        covers(kw) && h + 2 * pad >= kh && w + 2 * pad >= kw,
        "direct conv: kernel {kh}x{kw}, padding {pad} not covered"
    );
    let g = Geometry {
        cin,
        h,
        w,
        cout,
        kh,
        kw,
        pad,
        hout: h + 2 * pad + 1 - kh,
        wout: w + 2 * pad + 1 - kw,
    };
    assert_eq!(bias.len(), cout, "direct conv: bias");
    let packed = pack(raw_weights, cout, cin * kh * kw);
    let row_fmas = (cout.div_ceil(CHANNELS) * CHANNELS * cin * kh * kw * g.wout).max(1);
    let min_rows = (TASK_FMAS / row_fmas).max(1);
    let (image_in, image_out) = (cin * h * w, cout * g.hout * g.wout);
    match io {
        super::common::Io::Fresh(x) => {
            assert_eq!(x.len(), n * image_in, "direct conv: input size");
            let mut out: Vec<f32> = Vec::with_capacity(n * image_out);
            let at = super::common::SendPtr(out.as_mut_ptr());
            (0..n * g.hout)
                .into_par_iter()
                .with_min_len(min_rows)
                .for_each(|r| {
                    let (b, y) = (r / g.hout, r % g.hout);
                    // SAFETY: image b's output lies inside the allocation; each task writes only
                    // row y of it (every channel), read by no one until set_len below.
                    let rows = Rows {
                        at: super::common::SendPtr(unsafe { at.get().add(b * image_out) }),
                        channel_stride: g.hout * g.wout,
                        first_row: 0,
                    };
                    // SAFETY: x holds n images of image_in floats; rows has the output's layout.
                    unsafe {
                        output_row(
                            isa,
                            &g,
                            x.as_ptr().add(b * image_in),
                            &packed,
                            bias,
                            relu,
                            y,
                            rows,
                        )
                    };
                });
            // SAFETY: the tasks wrote every row of every channel of every image.
            unsafe { out.set_len(n * image_out) };
            out
        }
        super::common::Io::InPlace(x) => {
            assert!(
                cout == cin && (g.hout, g.wout) == (h, w) && x.len() == n * image_in,
                "direct conv in place: the output must have the input's shape"
            );
            // A band must cover the pad rows the next band reads above its first (see below).
            let band_rows = (band_floats / (cout * w).max(1))
                .max(pad)
                .clamp(1, h.max(1));
            let mut buffers: Vec<Vec<f32>> = (0..2)
                .map(|_| super::fastmath::par_filled(cout * band_rows * w, 1 << 16, |_, _| {}))
                .collect();
            let x_at = super::common::SendPtr(x.as_mut_ptr());
            // Writes a computed band (rows r0.. of image b, `len` rows) over the input.
            let flush = |band: &[f32], b: usize, r0: usize, len: usize| {
                band.par_chunks(band_rows * w)
                    .enumerate()
                    .for_each(|(o, src)| {
                        // SAFETY: rows r0..r0+len of channel o of image b lie inside the input; no
                        // band computed later reads them (the band loop), none is being computed.
                        unsafe {
                            std::ptr::copy_nonoverlapping(
                                src.as_ptr(),
                                x_at.get().add(((b * cout + o) * h + r0) * w),
                                len * w,
                            )
                        };
                    });
            };
            for b in 0..n {
                let mut pending: Option<(usize, usize, usize)> = None; // (buffer, r0, rows) computed, not yet written
                for (k, r0) in (0..h).step_by(band_rows).enumerate() {
                    let len = band_rows.min(h - r0);
                    let rows = Rows {
                        at: super::common::SendPtr(buffers[k % 2].as_mut_ptr()),
                        channel_stride: band_rows * w,
                        first_row: r0,
                    };
                    // SAFETY: image b of the input; this band reads input rows r0 - pad ..
                    // r0 + len + pad, and the bands written so far end at r0 - band_rows <= r0 - pad;
                    // its rows go to band buffer k % 2, whose previous band was written back.
                    let xb = super::common::SendPtr(unsafe { x_at.get().add(b * image_in) });
                    (r0..r0 + len)
                        .into_par_iter()
                        .with_min_len(min_rows)
                        .for_each(|y| {
                            // SAFETY: as above; row y of this band's buffer is this task's alone.
                            unsafe { output_row(isa, &g, xb.get(), &packed, bias, relu, y, rows) }
                        });
                    if let Some((i, pr, plen)) = pending.replace((k % 2, r0, len)) {
                        flush(&buffers[i], b, pr, plen);
                    }
                }
                if let Some((i, pr, plen)) = pending.take() {
                    flush(&buffers[i], b, pr, plen);
                }
            }
            buffers.clear();
            Vec::new()
        }
    }
}

/// Output row `y` of one image (every channel) into `dst`, in the widest loop the CPU has.
/// Safety: `x` points to the image's cin x h x w floats, `packed` is [`pack`]'s layout for
/// the geometry, `dst` has room for row `y` of every output channel.
#[allow(clippy::too_many_arguments)]
unsafe fn output_row(
    isa: Isa,
    g: &Geometry,
    x: *const f32,
    packed: &[f32],
    bias: &[f32],
    relu: bool,
    y: usize,
    dst: Rows,
) {
    assert_eq!(
        packed.len(),
        g.cout.div_ceil(CHANNELS) * g.cin * g.kh * g.kw * CHANNELS,
        "direct conv: packed weights"
    );
    match isa {
        // SAFETY: Isa::available found the CPU's features; the caller's contract bounds every access.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { rows_avx512(g, x, packed.as_ptr(), bias, relu, y, dst) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { rows_avx2(g, x, packed.as_ptr(), bias, relu, y, dst) },
        // SAFETY: the caller's contract.
        _ => unsafe { rows_portable(g, x, packed, bias, relu, y, dst) },
    }
}

/// The bias of output channels blk * CHANNELS.., zero past cout.
fn block_bias(bias: &[f32], blk: usize) -> [f32; CHANNELS] {
    std::array::from_fn(|c| bias.get(blk * CHANNELS + c).copied().unwrap_or(0.0))
}

/// [`output_row`] with 16 columns per strip in AVX-512 registers; edge strips load under
/// a per-tap mask (masked lanes read nothing), so no padding is ever read.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rows_avx512(
    g: &Geometry,
    x: *const f32,
    packed: *const f32,
    bias: &[f32],
    relu: bool,
    y: usize,
    dst: Rows,
) {
    use std::arch::x86_64::*;
    const L: usize = 16;
    let (taps, k) = (g.kh * g.kw, g.cin * g.kh * g.kw);
    let tap_rows = g.tap_rows(y);
    for x0 in (0..g.wout).step_by(L) {
        let width = L.min(g.wout - x0);
        let interior = g.interior(x0, L);
        let mut masks = [0u16; MAX_KERNEL_WIDTH];
        for (kx, m) in masks.iter_mut().enumerate().take(g.kw) {
            let (lo, hi) = g.valid_lanes(x0, kx, width);
            *m = (((1u32 << hi) - 1) & !((1u32 << lo) - 1)) as u16;
        }
        let store_mask: __mmask16 = ((1u32 << width) - 1) as u16;
        for blk in 0..g.cout.div_ceil(CHANNELS) {
            let b = block_bias(bias, blk);
            let mut acc: [__m512; CHANNELS] = std::array::from_fn(|c| _mm512_set1_ps(b[c]));
            for c in 0..g.cin {
                for ky in tap_rows.clone() {
                    // Input row y + ky - pad of channel c, at column x0 - pad (kx added below).
                    let row = x
                        .wrapping_add((c * g.h + y + ky - g.pad) * g.w + x0)
                        .wrapping_sub(g.pad);
                    let wrow = packed.add((blk * k + c * taps + ky * g.kw) * CHANNELS);
                    for kx in 0..g.kw {
                        let v = if interior {
                            _mm512_loadu_ps(row.add(kx))
                        } else {
                            _mm512_maskz_loadu_ps(masks[kx], row.wrapping_add(kx))
                        };
                        let wv = wrow.add(kx * CHANNELS);
                        for (cc, a) in acc.iter_mut().enumerate() {
                            *a = _mm512_fmadd_ps(_mm512_set1_ps(*wv.add(cc)), v, *a);
                        }
                    }
                }
            }
            for (cc, a) in acc
                .iter()
                .enumerate()
                .take(g.cout.saturating_sub(blk * CHANNELS))
            {
                let v = if relu {
                    _mm512_max_ps(*a, _mm512_setzero_ps())
                } else {
                    *a
                };
                let d = dst.row(blk * CHANNELS + cc, y, g.wout).add(x0);
                _mm512_mask_storeu_ps(d, store_mask, v);
            }
        }
    }
}

/// Output channels [`rows_avx2`] keeps in registers at once, over two vectors of columns:
/// 12 accumulators hide the FMAs' 4-cycle latency on two pipes with room to spare, and each
/// tap's 2 loads and 6 broadcasts feed 12 FMAs (8 channels x one vector: 9 loads for 8
/// FMAs, every pipe waiting on its accumulator).
const AVX2_GROUP: usize = 6;
/// Columns of one [`rows_avx2`] strip: two AVX2 vectors.
const AVX2_COLUMNS: usize = 16;

/// [`output_row`] with 16 columns per strip (two AVX2 vectors) and groups of up to
/// AVX2_GROUP output channels; edge strips read their rows from a zero-padded copy (AVX2's
/// masked loads may fault on masked-off lanes: fastmath::load_first8). One Zen 3 core
/// against 8 channels x one vector (scratch timings, medians of 11): 8 -> 16 at 512x768
/// 19.5 -> 16.8 ms, 3 -> 8 7x7 13.1 -> 10.9, 24 -> 24 at 256x384 15.9 -> 13.1, 72 -> 8 over
/// 24 slices 30.8 -> 25.6, 32 -> 1 1.9 -> 0.8; 16 -> 16 at 512x768 30-34 against 33-35 ms,
/// but 54 in a third of the processes (likely cache sets: its 16 planes lie 1.5 MB apart).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(
    g: &Geometry,
    x: *const f32,
    packed: *const f32,
    bias: &[f32],
    relu: bool,
    y: usize,
    dst: Rows,
) {
    const W: usize = AVX2_COLUMNS;
    let tap_rows = g.tap_rows(y);
    // Edge strips: the cin x kh input rows under them copied, zero outside the image, into
    // one padded block before any group reads it (written just before each read, a copy
    // stalled every load on store forwarding).
    let seg = W + g.kw - 1;
    let mut padded = Vec::new();
    // Groups as equal as AVX2_GROUP allows (8 channels: 4 + 4, not 6 + 2 with 4 accumulators).
    let groups = g.cout.div_ceil(AVX2_GROUP);
    for x0 in (0..g.wout).step_by(W) {
        let interior = g.interior(x0, W);
        if !interior {
            padded.resize(g.cin * tap_rows.len() * seg, 0.0);
            let (lo, hi) = g.valid_lanes(x0, 0, seg);
            for (r, dst_row) in padded.chunks_exact_mut(seg).enumerate() {
                let (c, ky) = (r / tap_rows.len(), tap_rows.start + r % tap_rows.len());
                dst_row.fill(0.0);
                if lo < hi {
                    // SAFETY: columns x0 + lo - pad .. x0 + hi - pad of an image row (valid_lanes).
                    let src = unsafe {
                        std::slice::from_raw_parts(
                            x.add((c * g.h + y + ky - g.pad) * g.w + x0 + lo - g.pad),
                            hi - lo,
                        )
                    };
                    dst_row[lo..hi].copy_from_slice(src);
                }
            }
        }
        let strip = Strip {
            x0,
            width: W.min(g.wout - x0),
            from: if interior { None } else { Some(&padded) },
        };
        for i in 0..groups {
            let (o0, o1) = (i * g.cout / groups, (i + 1) * g.cout / groups);
            // SAFETY: the caller's contract; channels o0..o1 exist.
            unsafe {
                match o1 - o0 {
                    6 => group_avx2::<6>(g, x, packed, bias, relu, y, dst, strip, o0),
                    5 => group_avx2::<5>(g, x, packed, bias, relu, y, dst, strip, o0),
                    4 => group_avx2::<4>(g, x, packed, bias, relu, y, dst, strip, o0),
                    3 => group_avx2::<3>(g, x, packed, bias, relu, y, dst, strip, o0),
                    2 => group_avx2::<2>(g, x, packed, bias, relu, y, dst, strip, o0),
                    _ => group_avx2::<1>(g, x, packed, bias, relu, y, dst, strip, o0),
                }
            }
        }
    }
}

/// Columns x0 .. x0 + width of an output row (width up to 16), and where their input rows
/// are read: the image (every tap inside it), or an edge strip's padded copy, one row of
/// 16 + kw - 1 per input channel and kernel row in reach.
#[derive(Clone, Copy)]
struct Strip<'a> {
    x0: usize,
    width: usize,
    from: Option<&'a [f32]>,
}

/// Output channels o0 .. o0 + G of one strip of row y ([`rows_avx2`]), each summed in
/// the AVX-512 loop's order (bias, then channels, kernel rows, kernel columns, fused
/// multiply-adds, zeros in the padding), so the two agree to the bit (the portable loop
/// rounds each product and skips the padding). Safety: as [`output_row`], o0 + G <= cout.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn group_avx2<const G: usize>(
    g: &Geometry,
    x: *const f32,
    packed: *const f32,
    bias: &[f32],
    relu: bool,
    y: usize,
    dst: Rows,
    strip: Strip,
    o0: usize,
) {
    use std::arch::x86_64::*;
    const W: usize = AVX2_COLUMNS;
    let (taps, k) = (g.kh * g.kw, g.cin * g.kh * g.kw);
    let Strip { x0, width, from } = strip;
    // Channel o's weight for input i sits at packed[((o / 8) * k + i) * 8 + o % 8] (pack).
    let weights: [*const f32; G] = std::array::from_fn(|j| {
        packed.add((o0 + j) / CHANNELS * k * CHANNELS + (o0 + j) % CHANNELS)
    });
    let mut acc: [[__m256; 2]; G] = std::array::from_fn(|j| [_mm256_set1_ps(bias[o0 + j]); 2]);
    let tap_rows = g.tap_rows(y);
    for c in 0..g.cin {
        for (r, ky) in tap_rows.clone().enumerate() {
            let src = match from {
                None => x.add((c * g.h + y + ky - g.pad) * g.w + x0 - g.pad),
                Some(padded) => padded
                    .as_ptr()
                    .add((c * tap_rows.len() + r) * (W + g.kw - 1)),
            };
            let i0 = c * taps + ky * g.kw;
            for kx in 0..g.kw {
                let (v0, v1) = (
                    _mm256_loadu_ps(src.add(kx)),
                    _mm256_loadu_ps(src.add(kx + 8)),
                );
                for (a, w) in acc.iter_mut().zip(&weights) {
                    let wv = _mm256_broadcast_ss(&*w.add((i0 + kx) * CHANNELS));
                    a[0] = _mm256_fmadd_ps(wv, v0, a[0]);
                    a[1] = _mm256_fmadd_ps(wv, v1, a[1]);
                }
            }
        }
    }
    for (j, a) in acc.iter().enumerate() {
        let d = dst.row(o0 + j, y, g.wout).add(x0);
        for (half, &v) in a.iter().enumerate() {
            let cols = width.saturating_sub(half * 8).min(8);
            if cols > 0 {
                let v = if relu {
                    _mm256_max_ps(v, _mm256_setzero_ps())
                } else {
                    v
                };
                store_first8(d.add(half * 8), cols, v);
            }
        }
    }
}

/// [`output_row`] one column at a time (CPUs without AVX2; the tests' second opinion).
unsafe fn rows_portable(
    g: &Geometry,
    x: *const f32,
    packed: &[f32],
    bias: &[f32],
    relu: bool,
    y: usize,
    dst: Rows,
) {
    let (taps, k) = (g.kh * g.kw, g.cin * g.kh * g.kw);
    // SAFETY (all reads): the caller's contract: x holds the image.
    let image = unsafe { std::slice::from_raw_parts(x, g.cin * g.h * g.w) };
    for blk in 0..g.cout.div_ceil(CHANNELS) {
        let wb = &packed[blk * k * CHANNELS..(blk + 1) * k * CHANNELS];
        for ox in 0..g.wout {
            let mut acc = block_bias(bias, blk);
            for c in 0..g.cin {
                for ky in g.tap_rows(y) {
                    let row = &image[(c * g.h + y + ky - g.pad) * g.w..][..g.w];
                    for kx in 0..g.kw {
                        let Some(&v) = (ox + kx).checked_sub(g.pad).and_then(|ix| row.get(ix))
                        else {
                            continue;
                        };
                        let wv = &wb[(c * taps + ky * g.kw + kx) * CHANNELS..][..CHANNELS];
                        for (a, &wt) in acc.iter_mut().zip(wv) {
                            *a += wt * v;
                        }
                    }
                }
            }
            for (cc, a) in acc
                .iter()
                .enumerate()
                .take(g.cout.saturating_sub(blk * CHANNELS))
            {
                let v = if relu { a.max(0.0) } else { *a };
                // SAFETY: the caller's contract: dst has room for row y of every channel.
                unsafe { *dst.row(blk * CHANNELS + cc, y, g.wout).add(ox) = v };
            }
        }
    }
}

/// dst (rows x cols, row-major, rows = the output channels of `packed`) += the sum over i of
/// weight i times the cols values of `planes` from `offsets[i]` (one per input channel and
/// tap): a strip of columns for CHANNELS output channels at a time in registers, each plane
/// value loaded once per strip and used by all of them.
pub(super) fn taps_over_planes(
    dst: &mut [f32],
    cols: usize,
    packed: &[f32],
    planes: &[f32],
    offsets: &[usize],
) {
    taps_over_planes_on(Isa::best(), dst, cols, packed, planes, offsets)
}

fn taps_over_planes_on(
    isa: Isa,
    dst: &mut [f32],
    cols: usize,
    packed: &[f32],
    planes: &[f32],
    offsets: &[usize],
) {
    let k = offsets.len();
    if k == 0 || cols == 0 {
        return; // no taps: dst keeps its bias
    }
    let rows = dst.len() / cols;
    // What the unchecked loads and stores of the vector loops rely on.
    assert!(
        dst.len() == rows * cols
            && packed.len() == rows.div_ceil(CHANNELS) * k * CHANNELS
            && offsets.iter().all(|&o| o + cols <= planes.len()),
        "direct taps: buffers do not fit"
    );
    match isa {
        // SAFETY: the CPU has the features (Isa::available), and the assert bounds every access.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { planes_avx512(dst, cols, packed, planes, offsets) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { planes_avx2(dst, cols, packed, planes, offsets) },
        _ => planes_portable(dst, cols, packed, planes, offsets),
    }
}

/// [`taps_over_planes`] in AVX-512 registers: 8 accumulators of 16 columns, one FMA per
/// output channel and plane vector, masked loads and stores for a partial last strip.
/// Safety: the CPU has AVX-512F; the buffers fit (taps_over_planes_on's assert).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn planes_avx512(
    dst: &mut [f32],
    cols: usize,
    packed: &[f32],
    planes: &[f32],
    offsets: &[usize],
) {
    use std::arch::x86_64::*;
    const L: usize = 16;
    let rows = dst.len() / cols;
    let k = offsets.len();
    let (pp, dp) = (planes.as_ptr(), dst.as_mut_ptr());
    for blk in 0..rows.div_ceil(CHANNELS) {
        let wb = packed.as_ptr().add(blk * k * CHANNELS);
        let live = CHANNELS.min(rows - blk * CHANNELS);
        for j0 in (0..cols).step_by(L) {
            let width = L.min(cols - j0);
            let mask: __mmask16 = ((1u32 << width) - 1) as u16;
            let mut acc = [_mm512_setzero_ps(); CHANNELS];
            for (i, &off) in offsets.iter().enumerate() {
                let v = _mm512_maskz_loadu_ps(mask, pp.add(off + j0));
                let w = wb.add(i * CHANNELS);
                for (c, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(_mm512_set1_ps(*w.add(c)), v, *a);
                }
            }
            for (c, a) in acc.iter().enumerate().take(live) {
                let d = dp.add((blk * CHANNELS + c) * cols + j0);
                _mm512_mask_storeu_ps(d, mask, _mm512_add_ps(_mm512_maskz_loadu_ps(mask, d), *a));
            }
        }
    }
}

/// [`taps_over_planes`] in AVX2 registers: 8 accumulators of 8 columns.
/// Safety: the CPU has AVX2 and FMA; the buffers fit (taps_over_planes_on's assert).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn planes_avx2(
    dst: &mut [f32],
    cols: usize,
    packed: &[f32],
    planes: &[f32],
    offsets: &[usize],
) {
    use std::arch::x86_64::*;
    const L: usize = 8;
    let rows = dst.len() / cols;
    let k = offsets.len();
    let (pp, dp) = (planes.as_ptr(), dst.as_mut_ptr());
    for blk in 0..rows.div_ceil(CHANNELS) {
        let wb = packed.as_ptr().add(blk * k * CHANNELS);
        let live = CHANNELS.min(rows - blk * CHANNELS);
        for j0 in (0..cols).step_by(L) {
            let width = L.min(cols - j0);
            let mut acc = [_mm256_setzero_ps(); CHANNELS];
            for (i, &off) in offsets.iter().enumerate() {
                let v = load_first8(pp.add(off + j0), width);
                let w = wb.add(i * CHANNELS);
                for (c, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(_mm256_broadcast_ss(&*w.add(c)), v, *a);
                }
            }
            for (c, a) in acc.iter().enumerate().take(live) {
                let d = dp.add((blk * CHANNELS + c) * cols + j0);
                store_first8(d, width, _mm256_add_ps(load_first8(d, width), *a));
            }
        }
    }
}

fn planes_portable(
    dst: &mut [f32],
    cols: usize,
    packed: &[f32],
    planes: &[f32],
    offsets: &[usize],
) {
    const L: usize = 16;
    let rows = dst.len() / cols;
    let k = offsets.len();
    for (blk, wb) in packed.chunks_exact(k * CHANNELS).enumerate() {
        let o0 = blk * CHANNELS;
        let live = CHANNELS.min(rows - o0);
        for j0 in (0..cols).step_by(L) {
            let width = L.min(cols - j0);
            let mut acc = [[0f32; L]; CHANNELS];
            for (&off, wv) in offsets.iter().zip(wb.chunks_exact(CHANNELS)) {
                let v = &planes[off + j0..off + j0 + width];
                for (a, &w) in acc.iter_mut().zip(wv) {
                    for (a, &x) in a.iter_mut().zip(v) {
                        *a += w * x;
                    }
                }
            }
            for (o, a) in acc.iter().enumerate().take(live) {
                let row = &mut dst[(o0 + o) * cols + j0..(o0 + o) * cols + j0 + width];
                for (d, &a) in row.iter_mut().zip(a) {
                    *d += a;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::values;
    use super::super::Io;
    use super::*;

    /// The definition in f64: bias + sum over channels and taps of weight x input, the
    /// padding read as zeros; with the sum of the terms' magnitudes (for the tolerance).
    fn naive(
        x: &[f32],
        wt: &[f32],
        bias: &[f32],
        (n, cin, h, w): (usize, usize, usize, usize),
        (cout, kh, kw): (usize, usize, usize),
        pad: usize,
    ) -> Vec<(f64, f64)> {
        let (hout, wout) = (h + 2 * pad + 1 - kh, w + 2 * pad + 1 - kw);
        let mut out = Vec::with_capacity(n * cout * hout * wout);
        for b in 0..n {
            for o in 0..cout {
                for y in 0..hout {
                    for ox in 0..wout {
                        let (mut sum, mut mag) = (bias[o] as f64, bias[o].abs() as f64);
                        for c in 0..cin {
                            for ky in 0..kh {
                                for kx in 0..kw {
                                    let (iy, ix) = (
                                        (y + ky) as isize - pad as isize,
                                        (ox + kx) as isize - pad as isize,
                                    );
                                    if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                        continue;
                                    }
                                    let t = wt[((o * cin + c) * kh + ky) * kw + kx] as f64
                                        * x[((b * cin + c) * h + iy as usize) * w + ix as usize]
                                            as f64;
                                    sum += t;
                                    mag += t.abs();
                                }
                            }
                        }
                        out.push((sum, mag));
                    }
                }
            }
        }
        out
    }

    /// Every loop this CPU has against the definition: 3x3 with padding 0-3, 1x5 / 5x1, 5x5,
    /// 7x7, 1x16 and 3x16 (the widest taken), widths below, at and past a strip (1, 2, 5-9,
    /// 16, 17, 20, 40 columns), maps narrower than the kernel's reach, kernel rows wholly in
    /// the padding, partial channel blocks (1, 2, 3, 5, 9, 13 outputs), two images, with and
    /// without ReLU; and in place (padding 1-3, bands of one row, i.e. of `pad` rows, up to
    /// the whole map), equal to the fresh output.
    #[test]
    fn stride1_matches_the_definition_on_every_isa() {
        // (n, cin, cout, h, w, kh, kw, pad)
        let cases = [
            (1, 3, 8, 5, 17, 3, 3, 1),
            (2, 4, 5, 6, 9, 3, 3, 1),
            (1, 2, 13, 4, 40, 3, 3, 0),
            (1, 6, 3, 7, 16, 3, 3, 2),
            (1, 5, 1, 3, 8, 1, 5, 0),
            (1, 5, 7, 9, 7, 5, 1, 2),
            (1, 3, 9, 9, 11, 7, 7, 3),
            (1, 2, 4, 1, 1, 3, 3, 1),
            (1, 4, 4, 1, 1, 3, 3, 1),
            (1, 16, 16, 6, 33, 3, 3, 1),
            // In place at padding 2 and 3 (bands of exactly `pad` rows), two images.
            (1, 5, 5, 9, 7, 5, 5, 2),
            (1, 3, 3, 10, 11, 7, 7, 3),
            (2, 4, 4, 7, 13, 3, 3, 1),
            // Kernel rows wholly in the padding; widths 2-6; the widest kernel taken.
            (1, 2, 3, 5, 6, 3, 3, 3),
            (1, 3, 2, 3, 2, 3, 3, 1),
            (1, 2, 3, 4, 20, 1, 16, 0),
            (1, 2, 9, 3, 5, 3, 16, 8),
            // AVX2's full groups of 6 channels (18 = 6 + 6 + 6), strips inside the image, also
            // under wide kernels (interior strips at x0 = 0 and 16, then a 1-column one).
            (1, 4, 18, 3, 70, 3, 3, 1),
            (1, 3, 7, 4, 48, 1, 16, 0),
            (1, 3, 9, 9, 40, 7, 7, 3),
            // The most inputs the engine sends here (72 channels x 9 taps).
            (1, 72, 8, 5, 11, 3, 3, 1),
        ];
        let mut seed = 3000;
        for &(n, cin, cout, h, w, kh, kw, pad) in &cases {
            seed += 3;
            let x = values(n * cin * h * w, seed);
            let wt = values(cout * cin * kh * kw, seed + 1);
            let bias = values(cout, seed + 2);
            let want = naive(&x, &wt, &bias, (n, cin, h, w), (cout, kh, kw), pad);
            for isa in Isa::available() {
                for relu in [false, true] {
                    let got = conv_on(
                        isa,
                        Io::Fresh(&x),
                        &wt,
                        &bias,
                        (n, cin, h, w),
                        (cout, kh, kw),
                        pad,
                        relu,
                        usize::MAX,
                    );
                    assert_eq!(got.len(), want.len());
                    for (i, (&g, &(s, mag))) in got.iter().zip(&want).enumerate() {
                        let s = if relu { s.max(0.0) } else { s };
                        assert!(
                            (g as f64 - s).abs() <= 1e-6 * (1.0 + mag),
                            "{isa:?} case {:?} relu {relu} value {i}: {g} vs {s}",
                            (n, cin, cout, h, w, kh, kw, pad)
                        );
                    }
                    if cout == cin && 2 * pad + 1 == kh && kh == kw {
                        for rows in [1, 2, h] {
                            let mut y = x.clone();
                            assert!(conv_on(
                                isa,
                                Io::InPlace(&mut y),
                                &wt,
                                &bias,
                                (n, cin, h, w),
                                (cout, kh, kw),
                                pad,
                                relu,
                                rows * cout * w
                            )
                            .is_empty());
                            assert_eq!(
                                y,
                                got,
                                "{isa:?} in place, case {:?}, {rows} rows per band",
                                (n, cin, cout, h, w, kh, kw, pad)
                            );
                        }
                    }
                }
            }
        }
    }

    /// The plane loops (strided convolutions) on every ISA this CPU has against the plain
    /// definition: partial channel blocks and strips, offsets into a plane.
    #[test]
    fn taps_over_planes_match_the_definition_on_every_isa() {
        for (i, &(rows, cols, k)) in [(8, 64, 9), (5, 37, 27), (21, 15, 4), (3, 1, 2), (9, 8, 3)]
            .iter()
            .enumerate()
        {
            let seed = 700 + 5 * i as u64;
            let planes = values(cols * 3 + k * 7 + 40, seed);
            let offsets: Vec<usize> = (0..k).map(|t| (t * 7) % 40 + t).collect();
            let weights = values(rows * k, seed + 1);
            let packed = pack(&weights, rows, k);
            let start = values(rows * cols, seed + 2);
            for isa in Isa::available() {
                let mut got = start.clone();
                taps_over_planes_on(isa, &mut got, cols, &packed, &planes, &offsets);
                for (r, row) in got.chunks(cols).enumerate() {
                    for (j, a) in row.iter().enumerate() {
                        // start + sum over taps of weight times plane value.
                        let want: f64 = start[r * cols + j] as f64
                            + (0..k)
                                .map(|t| weights[r * k + t] as f64 * planes[offsets[t] + j] as f64)
                                .sum::<f64>();
                        assert!(
                            (*a as f64 - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "{isa:?} case {i} ({r},{j}): {a} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
