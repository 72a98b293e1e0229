//! Raw-slice helpers the kernels share: candle storage as f32 slices, the pointer that
//! crosses rayon tasks, input/output buffers of a convolution, and the tile arithmetic.

use candle_core::{CpuStorage, DType, Layout, Result, Tensor};

/// Tasks per thread a convolution aims at before it splits output channels too.
pub(crate) const TASKS_PER_THREAD: usize = 4;

/// Whether a tensor takes the engine's own CPU f32 kernels (else candle's ops).
pub(crate) fn cpu_f32(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

/// A tensor's CPU storage (an error naming `op` on another device).
pub(crate) fn cpu_storage<'a>(
    op: &str,
    storage: &'a candle_core::Storage,
) -> Result<&'a CpuStorage> {
    match storage {
        candle_core::Storage::Cpu(s) => Ok(s),
        _ => candle_core::bail!("{op}: CPU tensors only"),
    }
}

/// The f32 slices of a custom op's contiguous CPU inputs (one error naming the op otherwise).
pub(crate) fn f32_inputs<'a, const K: usize>(
    op: &str,
    inputs: [(&'a CpuStorage, &Layout); K],
) -> Result<[&'a [f32]; K]> {
    let mut out = [&[][..]; K];
    for (slot, (s, l)) in out.iter_mut().zip(inputs) {
        let CpuStorage::F32(v) = s else {
            candle_core::bail!("{op}: f32 only");
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("{op}: inputs must be contiguous");
        };
        *slot = &v[a..b];
    }
    Ok(out)
}

/// The contiguous f32 values of the storage an in-place op writes (its first input).
pub(crate) fn f32_input_mut<'a>(
    op: &str,
    s: &'a mut CpuStorage,
    l: &Layout,
) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: f32 only");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{op}: inputs must be contiguous");
    };
    Ok(&mut v[a..b])
}

/// Rows of the GEMM kernel's tile (its 64-row microkernel): output-channel parts come in
/// multiples of it.
pub(crate) const GEMM_TILE: usize = 64;

/// Output channels per task of a convolution whose map makes `blocks` tasks: all of them
/// when that keeps every thread busy, else parts (multiples of GEMM_TILE) so the small
/// maps' few blocks still make TASKS_PER_THREAD tasks per thread.
pub(crate) fn output_channel_part(cout: usize, blocks: usize) -> usize {
    let tasks = TASKS_PER_THREAD * rayon::current_num_threads();
    if blocks >= tasks {
        cout
    } else {
        cout.div_ceil(tasks.div_ceil(blocks.max(1)))
            .next_multiple_of(GEMM_TILE)
            .min(cout)
    }
}

/// A block size near `block` (a multiple of `align`) that cuts `len` items into a multiple
/// of the thread count: three column blocks of a band on two threads kept one thread idle
/// for a third of it (the small models' full-resolution convolutions, band after band).
/// One block stays one block.
pub(crate) fn whole_rounds(len: usize, block: usize, align: usize) -> usize {
    let blocks = len.div_ceil(block.max(1));
    if blocks <= 1 {
        return block;
    }
    let rounded = blocks.next_multiple_of(rayon::current_num_threads().max(1));
    len.div_ceil(rounded).next_multiple_of(align.max(1))
}

/// dst's address, shared by tasks that write disjoint blocks of it.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);

impl SendPtr {
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// Where a convolution reads its input and writes its output.
pub(crate) enum Io<'a> {
    /// From `x` into a new buffer.
    Fresh(&'a [f32]),
    /// Over the input itself (same shape in and out): each band is computed into one of two
    /// band buffers and written over its rows only once the next band's planes hold the
    /// input rows it reads, so nothing image-sized is allocated at all.
    InPlace(&'a mut [f32]),
}

/// The output runs of wide-map columns start..end (column q is output pixel (q / wq, q % wq),
/// kept where q % wq < wout): (q, row, col, len) for each run of kept columns within a row.
/// How the f32 and bf16 convolutions crop their wide blocks.
pub(crate) fn output_runs(
    start: usize,
    end: usize,
    wq: usize,
    wout: usize,
) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    let mut q = start;
    std::iter::from_fn(move || {
        while q < end {
            let (first, row, col) = (q, q / wq, q % wq);
            let run_end = end.min(row * wq + wq);
            q = run_end;
            if col < wout {
                return Some((first, row, col, (row * wq + wout).min(run_end) - first));
            }
        }
        None
    })
}

unsafe impl Send for SendPtr {}

unsafe impl Sync for SendPtr {}
