//! Transition Flow Matching Euler sampler, and the noise it starts from.

use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{Device, Result, Tensor};

use crate::numpy_rng::Mt19937;

use super::config::Photometric;
use super::dit::StereoDit;
use super::lookup::Lookup;
use super::ops::{avg_pool, PhotometricInput};
use super::taps::Taps;

/// Standard-normal noise of the two samplers, each (B, 1, Hp, Wp) at padded full
/// resolution: drawn from a seed when its sampler starts, or given. Drawn late and dropped
/// once the sampler has added it, neither map is held beside the rest of the run (24 MB
/// each at 2964x2000, both held through the whole pass when drawn up front).
#[derive(Clone)]
pub enum Noise {
    Seed {
        seed: u32,
        shape: (usize, usize, usize, usize),
        device: Device,
        /// The stream where stage 1's values end, once drawn: stage 2's values follow them.
        after_stage1: Arc<Mutex<Option<Mt19937>>>,
    },
    Given {
        stage1: Tensor,
        stage2: Tensor,
    },
}

impl Noise {
    /// Noise from a seed, drawn exactly as the reference's fixtures draw it:
    /// `numpy.random.RandomState(seed).standard_normal(shape)` cast to f32, stage 1 first, then
    /// stage 2 from the same stream. Nothing is drawn until a sampler asks.
    pub fn from_seed(seed: u32, shape: (usize, usize, usize, usize), dev: &Device) -> Result<Self> {
        Ok(Self::Seed {
            seed,
            shape,
            device: dev.clone(),
            after_stage1: Arc::default(),
        })
    }

    /// Given noise maps, e.g. a reference case's.
    pub fn given(stage1: Tensor, stage2: Tensor) -> Self {
        Self::Given { stage1, stage2 }
    }

    /// Reads `noise.stage1` and `noise.stage2` from a safetensors file.
    pub fn from_file(path: &Path, dev: &Device) -> Result<Self> {
        let mut t = candle_core::safetensors::load(path, dev)?;
        let mut take = |name: &str| {
            t.remove(name).ok_or_else(|| {
                candle_core::Error::Msg(format!("{}: no tensor `{name}`", path.display()))
            })
        };
        Ok(Self::given(take("noise.stage1")?, take("noise.stage2")?))
    }

    /// StereoDiT_1/8's noise.
    pub fn stage1(&self) -> Result<Tensor> {
        self.stage(false)
    }

    /// StereoDiT_1/4's noise. From a seed its values follow stage 1's in the stream: they
    /// continue where [`Noise::stage1`] stopped, or stage 1's are drawn again first if it
    /// has not run (21 ms a map at 741x500 on a Zen 1 core).
    pub fn stage2(&self) -> Result<Tensor> {
        self.stage(true)
    }

    fn stage(&self, second: bool) -> Result<Tensor> {
        match self {
            Self::Given { stage1, stage2 } => Ok(if second { stage2 } else { stage1 }.clone()),
            Self::Seed {
                seed,
                shape,
                device,
                after_stage1,
            } => {
                let n = count(*shape);
                let mut rng = if second {
                    lock(after_stage1).clone().unwrap_or_else(|| {
                        let mut rng = Mt19937::new(*seed);
                        rng.skip_standard_normals(n);
                        rng
                    })
                } else {
                    Mt19937::new(*seed)
                };
                let values = rng.standard_normal_f32(n);
                if !second {
                    *lock(after_stage1) = Some(rng);
                }
                Tensor::from_vec(values, *shape, device)
            }
        }
    }
}

/// The saved stream. It is only ever replaced whole, so a lock poisoned by a panic elsewhere
/// still holds a usable state.
fn lock(m: &Mutex<Option<Mt19937>>) -> std::sync::MutexGuard<'_, Option<Mt19937>> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn count(shape: (usize, usize, usize, usize)) -> usize {
    shape.0 * shape.1 * shape.2 * shape.3
}

/// What the sampler needs besides the DiT: the stage lookup and the padded images.
pub struct SamplerInputs<'a> {
    pub lookup: &'a Lookup,
    /// Stage scale s: the lookup runs at 1/s.
    pub scale: usize,
    pub left: &'a Tensor,
    pub right: &'a Tensor,
    pub sigma_max: f64,
    /// What the StereoDiT reads as U (config dit.photometric).
    pub photometric: Photometric,
}

/// x = prior + sigma_max * eps; for k < N, t = k/N: C = lookup(avgpool_s(x)/s) nearest-up,
/// U = photometric features at x (ops::PhotometricInput), x += v(x, t, C, U) / N. Taps
/// `<prefix>x0`, `<prefix>step<k>.*`, `<prefix>out`.
///
/// The prior and the noise are taken and dropped once x0 is made: at full resolution each is
/// a 24 MB map that the StereoDiT's peak need not hold.
pub fn sample(
    dit: &StereoDit,
    prior: Tensor,
    eps: Tensor,
    steps: usize,
    inp: &SamplerInputs,
    taps: &mut Taps,
    prefix: &str,
) -> Result<Tensor> {
    let s = inp.scale;
    if eps.dims() != prior.dims() {
        candle_core::bail!(
            "{prefix}: noise {:?} does not match the padded disparity {:?}",
            eps.dims(),
            prior.dims()
        );
    }
    let mut x = (prior + (eps * inp.sigma_max)?)?;
    let photometric = PhotometricInput::new(inp.photometric, inp.left, inp.right)?;
    taps.put(&format!("{prefix}x0"), &x);
    for k in 0..steps {
        let t = k as f64 / steps as f64;
        let pooled = (avg_pool(&x, s)? / s as f64)?;
        let cost = inp.lookup.sample(&pooled)?;
        let unc = photometric.at(inp.left, inp.right, &x)?;
        let step = format!("{prefix}step{k}.");
        let v = dit.forward(&x, t, &cost, &unc, taps, &step)?;
        x = (x + (&v / steps as f64)?)?;
        taps.put(&format!("{step}cost"), &cost);
        taps.put(&format!("{step}unc"), &unc);
        taps.put(&format!("{step}v"), &v);
        taps.put(&format!("{step}x"), &x);
    }
    taps.put(&format!("{prefix}out"), &x);
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_noise_matches_numpy_legacy_standard_normal() {
        // numpy.random.RandomState(2024).standard_normal(6).astype(np.float32)
        let expected = [
            1.6680473f32,
            0.7373477,
            -0.20153776,
            -0.15091194,
            0.9160518,
            1.1603296,
        ];
        let noise = Noise::from_seed(2024, (1, 1, 2, 3), &Device::Cpu).unwrap();
        let got = noise
            .stage1()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (g, e) in got.iter().zip(&expected) {
            assert!((g - e).abs() <= 1e-6, "{got:?} vs {expected:?}");
        }
    }

    /// Stage 2's noise, drawn on its own, continues the stream where stage 1's ends: the two
    /// are the first and second half of one draw of twice the values.
    #[test]
    fn seeded_stage2_noise_follows_stage1_in_one_stream() {
        let shape = (1, 1, 5, 7);
        let noise = Noise::from_seed(11, shape, &Device::Cpu).unwrap();
        let both = Mt19937::new(11).standard_normal_f32(2 * 35);
        let values = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // Stage 2 first (stage 1's values drawn again), then in the sampler's order (stage 2
        // resumes the stream stage 1 left), and stage 2 again from that saved stream.
        let fresh = Noise::from_seed(11, shape, &Device::Cpu).unwrap();
        assert_eq!(values(fresh.stage2().unwrap()), both[35..]);
        assert_eq!(values(noise.stage1().unwrap()), both[..35]);
        assert_eq!(values(noise.stage2().unwrap()), both[35..]);
        assert_eq!(values(noise.stage2().unwrap()), both[35..]);
        assert_eq!(noise.stage2().unwrap().dims(), &[1, 1, 5, 7]);
    }
}
