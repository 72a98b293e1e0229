//! The binary's allocator: the system's, except that large blocks are mappings of their own,
//! advised to transparent huge pages and kept for reuse a while after they are freed.
//!
//! Why: a pair's forward pass allocates and frees hundreds of tensors of a megabyte or more (a
//! stage's feature maps, correlation volumes, the GRU's gates every iteration). Under glibc
//! most of them were fresh mappings (its dynamic threshold stops at 32 MB and its heaps are
//! trimmed), which the kernel faults in and zeroes 4 KB at a time: 1.44 million page faults
//! for stereoflow-s at 960x540, a tenth of the run's CPU time in the kernel. Here a block of
//! at least MIN_MAPPED bytes is a mapping advised with `MADV_HUGEPAGE` (where THP is in
//! "madvise" or "always" mode, its 2 MB-aligned stretches fault in 2 MB at a time; small
//! pages elsewhere), and a freed one is kept, resident, for the next request of a similar
//! size. Kept bytes are capped at half the live ones within 64-256 MB, checked as blocks are
//! kept, and a request the cache cannot serve first gives back what would take the mapped
//! bytes more than 64 MB past the largest live total so far: that is all the cache adds to
//! the peak.
//!
//! Installed by the binary (`main.rs`) and by `examples/bench_ops.rs`, so that ops are timed
//! as the binary runs them; the library leaves the choice to its user.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Blocks at least this large (and aligned to at most a page) are mapped here.
const MIN_MAPPED: usize = 1 << 20;
const PAGE: usize = 4096;
/// A mapping starts with one page holding its length (`dealloc` knows only the layout's size,
/// and a kept mapping may be larger than the block it serves); the block starts after it.
const HEADER: usize = PAGE;
/// A mapping holds a block snugly when the block needs at least 2/3 of it: a kept mapping
/// serves only such requests, and a block shrunk below that gives its tail back.
fn snug(mapping_len: usize, needed_len: usize) -> bool {
    mapping_len * 2 <= needed_len * 3
}

const KEPT_SLOTS: usize = 64;
/// Kept bytes at most LIVE / KEPT_SHARE within KEPT_FLOOR..KEPT_CEIL. Half of the live
/// bytes rather than an eighth: stereoflow-cpu on Motorcycle at 2 threads (AMD EPYC, runs
/// alternating) spends 0.42-0.58 s of sys time instead of 0.63-0.82 s, wall 2.09-2.35 s
/// instead of 2.19-2.48 s, for a peak of 207 MB instead of 174 MB (2.40 GB instead of 2.32
/// at 2964x1988). A floor of 64 MB rather than 16: the encoders' full-resolution maps (25 MB
/// at Motorcycle) are made and freed while few bytes are live; under a 16 MB cap each is
/// unmapped and the next faulted in and zeroed afresh (the 8 -> 16 1x1 convolution takes
/// 23 ms in the run against 7.5 ms alone); with 64 MB, sys 0.43-0.53 s instead of
/// 0.64-0.81 s, wall median 2.75 s instead of 2.88 s, peak 219 MB instead of 197 MB. The
/// memory guard counts the floor in its fixed cost.
const KEPT_SHARE: usize = 2;
pub const KEPT_FLOOR: usize = 64 << 20;
const KEPT_CEIL: usize = 256 << 20;

pub struct HugePageAlloc;

fn mapped(layout: &Layout) -> bool {
    cfg!(target_os = "linux") && layout.size() >= MIN_MAPPED && layout.align() <= PAGE
}

/// Freed mappings, resident, awaiting reuse: (address, length, age); length 0 = empty slot.
struct Kept {
    blocks: [(usize, usize, u64); KEPT_SLOTS],
    bytes: usize,
    clock: u64,
}

static KEPT: Mutex<Kept> = Mutex::new(Kept {
    blocks: [(0, 0, 0); KEPT_SLOTS],
    bytes: 0,
    clock: 0,
});
/// Bytes of mappings handed out and not yet freed.
static LIVE: AtomicUsize = AtomicUsize::new(0);
/// The largest LIVE total so far, as of the last new mapping.
static PEAK_LIVE: AtomicUsize = AtomicUsize::new(0);

impl Kept {
    /// Removes the oldest kept mapping: (address, length).
    fn pop_oldest(&mut self) -> Option<(usize, usize)> {
        let (_, i) = self
            .blocks
            .iter()
            .enumerate()
            .filter(|(_, b)| b.1 != 0)
            .map(|(i, b)| (b.2, i))
            .min()?;
        let (p, len, _) = std::mem::take(&mut self.blocks[i]);
        self.bytes -= len;
        Some((p, len))
    }
}

fn kept() -> std::sync::MutexGuard<'static, Kept> {
    KEPT.lock().unwrap_or_else(|e| e.into_inner())
}

/// The smallest kept mapping of `len` bytes or more that is not too large for it.
fn take_kept(len: usize) -> Option<(usize, usize)> {
    let mut k = kept();
    let (_, i) = k
        .blocks
        .iter()
        .enumerate()
        .filter(|(_, b)| b.1 >= len && snug(b.1, len))
        .map(|(i, b)| (b.1, i))
        .min()?;
    let (p, l, _) = std::mem::take(&mut k.blocks[i]);
    k.bytes -= l;
    Some((p, l))
}

/// Keeps a freed mapping, evicting the oldest kept ones to stay under the cap; one larger
/// than the cap is returned to the system.
fn keep(p: usize, len: usize) {
    let cap = (LIVE.load(Ordering::Relaxed) / KEPT_SHARE).clamp(KEPT_FLOOR, KEPT_CEIL);
    if len > cap {
        unsafe { unmap(p, len) };
        return;
    }
    // Evicted mappings are unmapped after the lock is released (munmap of a large mapping is
    // slow, and every large allocation waits on the lock).
    let mut evicted = [(0usize, 0usize); KEPT_SLOTS];
    let mut n = 0;
    let mut unkept = None;
    {
        let mut k = kept();
        // Ends with room for len and a free slot (once every slot is empty, bytes is 0).
        while k.bytes + len > cap || k.blocks.iter().all(|b| b.1 != 0) {
            let Some(block) = k.pop_oldest() else {
                break;
            };
            evicted[n] = block;
            n += 1;
        }
        if let Some(slot) = k.blocks.iter().position(|b| b.1 == 0) {
            k.clock += 1;
            let age = k.clock;
            k.blocks[slot] = (p, len, age);
            k.bytes += len;
        } else {
            unkept = Some((p, len)); // not reached (see the loop), but never leak a mapping
        }
    }
    for &(q, l) in evicted[..n].iter().chain(unkept.iter()) {
        unsafe { unmap(q, l) };
    }
}

/// Before a new mapping of `len` bytes: unmaps the oldest kept ones until the mapped bytes
/// (live, kept and the new one) are at most KEPT_FLOOR above the largest live total so far
/// (or the cache is empty). So the cache adds at most KEPT_FLOOR to the peak, and keeps its
/// blocks wherever the live bytes are below their peak. Kept blocks of sizes no longer asked
/// for had added up to the cap, 256 MB, to the full-size peak; with no allowance above the
/// live peak, Motorcycle's page faults rose from 64 to 101 thousand.
fn give_back_kept(len: usize) {
    let live = LIVE.load(Ordering::Relaxed) + len;
    let ceiling = PEAK_LIVE.fetch_max(live, Ordering::Relaxed).max(live) + KEPT_FLOOR;
    let mut evicted = [(0usize, 0usize); KEPT_SLOTS];
    let mut n = 0;
    {
        let mut k = kept();
        while live + k.bytes > ceiling {
            let Some(block) = k.pop_oldest() else {
                break;
            };
            evicted[n] = block;
            n += 1;
        }
    }
    for &(q, l) in &evicted[..n] {
        unsafe { unmap(q, l) };
    }
}

#[cfg(target_os = "linux")]
unsafe fn map(len: usize) -> usize {
    // SAFETY: an anonymous private mapping; no existing memory is touched.
    let p = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            len,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
            -1,
            0,
        )
    };
    if p == libc::MAP_FAILED {
        return 0;
    }
    // Advice only: where THP is off or unavailable the mapping works with small pages.
    // SAFETY: the range is the mapping just made.
    unsafe { libc::madvise(p, len, libc::MADV_HUGEPAGE) };
    p as usize
}

#[cfg(target_os = "linux")]
unsafe fn unmap(p: usize, len: usize) {
    // SAFETY: p..p+len is a mapping made by `map` (or mremap) of this length, owned by no block.
    unsafe { libc::munmap(p as *mut libc::c_void, len) };
}

#[cfg(not(target_os = "linux"))]
unsafe fn map(_len: usize) -> usize {
    unreachable!("mapped() is false off Linux")
}

#[cfg(not(target_os = "linux"))]
unsafe fn unmap(_p: usize, _len: usize) {
    unreachable!("mapped() is false off Linux")
}

fn needed(size: usize) -> Option<usize> {
    size.checked_add(HEADER)?.checked_next_multiple_of(PAGE)
}

/// A block of `size` bytes in a mapping (kept or new) and whether it reads as zeros.
unsafe fn take(size: usize) -> (*mut u8, bool) {
    let Some(len) = needed(size) else {
        return (std::ptr::null_mut(), false);
    };
    let (base, len, fresh) = match take_kept(len) {
        Some((p, l)) => (p, l, false),
        None => {
            give_back_kept(len);
            (unsafe { map(len) }, len, true)
        }
    };
    if base == 0 {
        return (std::ptr::null_mut(), false);
    }
    LIVE.fetch_add(len, Ordering::Relaxed);
    // SAFETY: the header page is the mapping's first, owned by this block from now on.
    unsafe { (base as *mut usize).write(len) };
    ((base + HEADER) as *mut u8, fresh)
}

/// The mapping (address, length) a block lies in.
unsafe fn mapping_of(ptr: *mut u8) -> (usize, usize) {
    let base = ptr as usize - HEADER;
    // SAFETY: ptr came from `take`, which wrote the length in the page before it.
    (base, unsafe { (base as *const usize).read() })
}

// SAFETY: every block is either the system allocator's (small or over-aligned layouts, decided
// by the layout alone, so `dealloc` and `realloc` route a block back to whoever made it) or the
// part after the header page of a private mapping at least HEADER + size bytes long, so page
// aligned (>= the layout's alignment); a mapping serves one block at a time (kept ones are
// removed from the cache when handed out).
unsafe impl GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if mapped(&layout) {
            unsafe { take(layout.size()).0 }
        } else {
            unsafe { System.alloc(layout) }
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if mapped(&layout) {
            let (p, fresh) = unsafe { take(layout.size()) };
            if !fresh && !p.is_null() {
                // A kept mapping holds its last block's bytes. SAFETY: p holds layout.size().
                unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
            }
            p
        } else {
            unsafe { System.alloc_zeroed(layout) }
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if mapped(&layout) {
            let (base, len) = unsafe { mapping_of(ptr) };
            LIVE.fetch_sub(len, Ordering::Relaxed);
            keep(base, len);
        } else {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY (caller): new_size > 0 and, rounded to the alignment, fits isize.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        match (mapped(&layout), mapped(&new_layout)) {
            (false, false) => unsafe { System.realloc(ptr, layout, new_size) },
            #[cfg(target_os = "linux")]
            (true, true) => {
                let (base, len) = unsafe { mapping_of(ptr) };
                let Some(want) = needed(new_size) else {
                    return std::ptr::null_mut();
                };
                if want <= len {
                    if !snug(len, want) {
                        // Much smaller now: give the tail back (a shrink never moves).
                        // SAFETY: base..base+len is this block's mapping; want > HEADER.
                        let p = unsafe { libc::mremap(base as *mut libc::c_void, len, want, 0) };
                        if p != libc::MAP_FAILED {
                            LIVE.fetch_sub(len - want, Ordering::Relaxed);
                            // SAFETY: the header page is the mapping's first, still mapped.
                            unsafe { (base as *mut usize).write(want) };
                        }
                    }
                    return ptr; // the mapping already holds it
                }
                // The kernel moves the pages (no copy); the advice goes with the mapping.
                // SAFETY: base..base+len is this block's mapping.
                let p = unsafe {
                    libc::mremap(base as *mut libc::c_void, len, want, libc::MREMAP_MAYMOVE)
                };
                if p == libc::MAP_FAILED {
                    return std::ptr::null_mut();
                }
                LIVE.fetch_add(want, Ordering::Relaxed);
                LIVE.fetch_sub(len, Ordering::Relaxed);
                // SAFETY: the header page moved with the mapping.
                unsafe { (p as *mut usize).write(want) };
                (p as usize + HEADER) as *mut u8
            }
            _ => {
                // Across the threshold: a new block from the other side, then a copy.
                let new = unsafe { self.alloc(new_layout) };
                if !new.is_null() {
                    // SAFETY: both blocks hold at least min(old, new) bytes and do not overlap.
                    unsafe {
                        std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                        self.dealloc(ptr, layout);
                    }
                }
                new
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every route (small, mapped, and realloc within and across the threshold) keeps the
    /// bytes, hands out zeros where asked and aligned blocks, and frees without faults.
    #[test]
    fn blocks_keep_their_bytes_on_every_route() {
        let a = HugePageAlloc;
        // Up, then down: realloc within the mapped range both grows and shrinks its mapping.
        let sizes = [
            64usize,
            100_000,
            MIN_MAPPED - 8,
            MIN_MAPPED,
            MIN_MAPPED + 12_345,
            3 * MIN_MAPPED,
            20 * MIN_MAPPED,
            MIN_MAPPED + 1,
            3 * MIN_MAPPED,
            64,
        ];
        // Every 509th byte and the last (whole-block loops are slow in the test profile).
        let probes = |n: usize| (0..n).step_by(509).chain([n - 1]);
        for &align in &[8usize, 64, PAGE, 2 * PAGE] {
            for &size in &sizes {
                let layout = Layout::from_size_align(size, align).unwrap();
                unsafe {
                    let z = a.alloc_zeroed(layout);
                    assert!(!z.is_null() && (z as usize).is_multiple_of(align));
                    assert!(
                        probes(size).all(|i| *z.add(i) == 0),
                        "zeroed {size} / {align}"
                    );
                    std::ptr::write_bytes(z, 0xa5, size); // dirty, for the next one to reuse
                    a.dealloc(z, layout);
                    let mut p = a.alloc(layout);
                    assert!(!p.is_null() && (p as usize).is_multiple_of(align));
                    let fill =
                        |p: *mut u8, n: usize| probes(n).for_each(|i| *p.add(i) = (i % 251) as u8);
                    fill(p, size);
                    let mut cur = layout;
                    for &new_size in &sizes {
                        p = a.realloc(p, cur, new_size);
                        assert!(!p.is_null() && (p as usize).is_multiple_of(align));
                        let kept = cur.size().min(new_size);
                        assert!(
                            probes(cur.size())
                                .filter(|&i| i < kept)
                                .all(|i| *p.add(i) == (i % 251) as u8),
                            "realloc {} -> {new_size} / {align}",
                            cur.size()
                        );
                        fill(p, new_size);
                        cur = Layout::from_size_align(new_size, align).unwrap();
                    }
                    a.dealloc(p, cur);
                }
            }
        }
    }

    /// Reused mappings (kept after a free, possibly larger than the request) come back zeroed
    /// when asked, and no mapping serves two live blocks: threads allocating and freeing
    /// blocks of many sizes each stamp their blocks and find their stamps intact at the free.
    #[test]
    fn kept_mappings_serve_one_block_at_a_time() {
        let threads: Vec<_> = (0..4u8)
            .map(|t| {
                std::thread::spawn(move || {
                    let a = HugePageAlloc;
                    let mut live: Vec<(*mut u8, Layout, u8)> = Vec::new();
                    let mut seed = 0x9e37_79b9u32.wrapping_mul(t as u32 + 1);
                    let mut next = || {
                        seed ^= seed << 13;
                        seed ^= seed >> 17;
                        seed ^= seed << 5;
                        seed
                    };
                    let check = |p: *mut u8, l: Layout, stamp: u8| {
                        for at in (0..l.size()).step_by(4093).chain([l.size() - 1]) {
                            assert_eq!(
                                unsafe { *p.add(at) },
                                stamp,
                                "block of {} bytes lost its stamp at {at}",
                                l.size()
                            );
                        }
                    };
                    for i in 0..300 {
                        if live.len() >= 3 || (next() % 3 == 0 && !live.is_empty()) {
                            let (p, l, stamp) = live.swap_remove(next() as usize % live.len());
                            check(p, l, stamp);
                            unsafe { a.dealloc(p, l) };
                        } else {
                            let size = MIN_MAPPED + (next() as usize % (10 * MIN_MAPPED));
                            let l = Layout::from_size_align(size, 64).unwrap();
                            let zeroed = next() % 2 == 0;
                            let p = unsafe {
                                if zeroed {
                                    a.alloc_zeroed(l)
                                } else {
                                    a.alloc(l)
                                }
                            };
                            assert!(!p.is_null());
                            if zeroed {
                                check(p, l, 0);
                            }
                            let stamp = t * 64 + (i % 63) as u8 + 1;
                            unsafe { std::ptr::write_bytes(p, stamp, size) };
                            live.push((p, l, stamp));
                        }
                    }
                    for (p, l, stamp) in live {
                        check(p, l, stamp);
                        unsafe { a.dealloc(p, l) };
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        let k = kept();
        assert!(
            k.bytes == k.blocks.iter().map(|b| b.1).sum::<usize>(),
            "the kept byte count drifted"
        );
    }
}
