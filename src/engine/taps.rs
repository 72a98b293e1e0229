//! Named intermediate tensors (weights-spec/README.md section 4), recorded when enabled.

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{Device, Tensor};

/// Tensors by tap name, and (when timing) the wall time between stage marks:
/// the hook through which `infer --timings` and the benchmarks time the one
/// cascade, `StereoFlow::forward`.
#[derive(Default)]
pub struct Taps {
    enabled: bool,
    tensors: HashMap<String, Tensor>,
    clock: Option<(Instant, Vec<(&'static str, f64)>)>,
}

impl Taps {
    /// Records every tap.
    pub fn recording() -> Self {
        Self {
            enabled: true,
            ..Self::default()
        }
    }

    /// Records nothing (the cost of a tap is then one branch).
    pub fn disabled() -> Self {
        Self::default()
    }

    /// Records no tensors, only the time between [`Taps::mark`]s.
    pub fn timing() -> Self {
        Self {
            clock: Some((Instant::now(), Vec::new())),
            ..Self::default()
        }
    }

    /// Ends the stage `name`: its wall time is the time since the previous mark (or since
    /// the taps were made). When timing, it first waits for `device` to finish the queued
    /// work: a GPU's ops return before they have run.
    pub fn mark(&mut self, name: &'static str, device: &Device) -> candle_core::Result<()> {
        if let Some((last, stages)) = &mut self.clock {
            device.synchronize()?;
            let now = Instant::now();
            stages.push((name, (now - *last).as_secs_f64()));
            *last = now;
        }
        Ok(())
    }

    /// Seconds of stage `name` (0 if it was not marked).
    pub fn seconds(&self, name: &str) -> f64 {
        self.clock.as_ref().map_or(0.0, |(_, st)| {
            st.iter().filter(|(n, _)| *n == name).map(|(_, s)| s).sum()
        })
    }

    pub fn is_enabled(&self) -> bool {
        self.enabled
    }

    pub fn put(&mut self, name: &str, t: &Tensor) {
        if self.enabled {
            self.tensors.insert(name.to_string(), t.clone());
        }
    }

    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    pub fn into_map(self) -> HashMap<String, Tensor> {
        self.tensors
    }
}
