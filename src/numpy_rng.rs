//! NumPy's legacy `RandomState` (MT19937), enough to reproduce bit for bit
//! `np.random.seed(s); np.random.permutation(n)` (the Scene Flow subset) and
//! `np.random.RandomState(s).standard_normal(n)` (the sampler's seeded noise,
//! so the engine and the PyTorch reference draw the same noise from a seed).

#[derive(Clone)]
pub struct Mt19937 {
    state: [u32; 624],
    index: usize,
    /// The second value of the last polar Box-Muller pair, as NumPy caches it.
    cached_gauss: Option<f64>,
}

impl Mt19937 {
    /// `np.random.seed(seed)` for an integer seed (MT's init_genrand).
    pub fn new(seed: u32) -> Self {
        let mut state = [0u32; 624];
        state[0] = seed;
        for i in 1..624 {
            let prev = state[i - 1];
            state[i] = 1812433253u32
                .wrapping_mul(prev ^ (prev >> 30))
                .wrapping_add(i as u32);
        }
        Self {
            state,
            index: 624,
            cached_gauss: None,
        }
    }

    fn twist(&mut self) {
        const UPPER: u32 = 0x8000_0000;
        const LOWER: u32 = 0x7fff_ffff;
        for i in 0..624 {
            let y = (self.state[i] & UPPER) | (self.state[(i + 1) % 624] & LOWER);
            let mut next = self.state[(i + 397) % 624] ^ (y >> 1);
            if y & 1 != 0 {
                next ^= 0x9908_b0df;
            }
            self.state[i] = next;
        }
        self.index = 0;
    }

    pub fn next_u32(&mut self) -> u32 {
        if self.index >= 624 {
            self.twist();
        }
        let mut y = self.state[self.index];
        self.index += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^= y >> 18;
        y
    }

    fn next_u64(&mut self) -> u64 {
        let hi = self.next_u32() as u64;
        let lo = self.next_u32() as u64;
        (hi << 32) | lo
    }

    /// NumPy's legacy `random_interval`: uniform in [0, max] by masked rejection.
    pub fn interval(&mut self, max: u64) -> u64 {
        if max == 0 {
            return 0;
        }
        let mut mask = max;
        for s in [1, 2, 4, 8, 16, 32] {
            mask |= mask >> s;
        }
        loop {
            let v = if max <= 0xffff_ffff {
                (self.next_u32() as u64) & mask
            } else {
                self.next_u64() & mask
            };
            if v <= max {
                return v;
            }
        }
    }

    /// NumPy's `random_standard_uniform`: 53 random bits in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// NumPy's `legacy_gauss` (polar Box-Muller; the pair's first value is
    /// returned second, from the cache), i.e. `RandomState.standard_normal`.
    pub fn standard_normal(&mut self) -> f64 {
        if let Some(g) = self.cached_gauss.take() {
            return g;
        }
        loop {
            let x1 = 2.0 * self.next_f64() - 1.0;
            let x2 = 2.0 * self.next_f64() - 1.0;
            let r2 = x1 * x1 + x2 * x2;
            if r2 < 1.0 && r2 != 0.0 {
                let f = (-2.0 * r2.ln() / r2).sqrt();
                self.cached_gauss = Some(f * x1);
                return f * x2;
            }
        }
    }

    /// `RandomState(seed).standard_normal(n).astype(np.float32)` continued
    /// from the current state.
    pub fn standard_normal_f32(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.standard_normal() as f32).collect()
    }

    /// Advances the stream past `n` standard normals, as `standard_normal_f32(n)` would.
    pub fn skip_standard_normals(&mut self, n: usize) {
        for _ in 0..n {
            self.standard_normal();
        }
    }

    /// `np.random.permutation(n)`: Fisher-Yates from the end.
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut arr: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = self.interval(i as u64) as usize;
            arr.swap(i, j);
        }
        arr
    }
}

/// The indices kept by RAFT-Stereo / DEFOM-Stereo's validation subset:
/// `set(permutation(n)[:k])` after `seed(seed)`, returned in ascending order
/// (their loop walks the sorted file list and keeps members of the set).
pub fn subset_indices(n: usize, k: usize, seed: u32) -> Vec<usize> {
    let mut rng = Mt19937::new(seed);
    let mut chosen: Vec<usize> = rng.permutation(n).into_iter().take(k).collect();
    chosen.sort_unstable();
    chosen
}
