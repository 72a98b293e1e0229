//! Several samples of the generative sampler for one pair: their per-pixel
//! mean or median is the disparity, their spread the uncertainty.

use crate::io::DisparityMap;

/// How samples combine into the disparity written.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Reduce {
    #[default]
    Mean,
    Median,
}

/// The reduced disparity and the per-pixel standard deviation (population: divided
/// by N) of equally sized samples. A pixel where any sample is not finite is not
/// finite in both. The median of an even count is the mean of the middle two.
pub fn reduce(samples: &[DisparityMap], how: Reduce) -> (DisparityMap, DisparityMap) {
    let (w, h) = samples[0].size();
    let n = samples.len();
    let mut value = Vec::with_capacity(w * h);
    let mut std = Vec::with_capacity(w * h);
    let mut column = vec![0f64; n];
    for i in 0..w * h {
        for (c, s) in column.iter_mut().zip(samples) {
            *c = s.data[i] as f64;
        }
        if column.iter().any(|v| !v.is_finite()) {
            value.push(f32::NAN);
            std.push(f32::NAN);
            continue;
        }
        let mean = column.iter().sum::<f64>() / n as f64;
        let var = column.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
        let v = match how {
            Reduce::Mean => mean,
            Reduce::Median => {
                column.sort_by(f64::total_cmp);
                if n % 2 == 1 {
                    column[n / 2]
                } else {
                    0.5 * (column[n / 2 - 1] + column[n / 2])
                }
            }
        };
        value.push(v as f32);
        std.push(var.sqrt() as f32);
    }
    (DisparityMap::new(w, h, value), DisparityMap::new(w, h, std))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_median_and_spread() {
        let s: Vec<DisparityMap> = [[1.0, 5.0], [2.0, 5.0], [6.0, f32::INFINITY], [3.0, 5.0]]
            .iter()
            .map(|v| DisparityMap::new(2, 1, v.to_vec()))
            .collect();
        let (mean, std) = reduce(&s, Reduce::Mean);
        assert_eq!(mean.data[0], 3.0);
        assert!((std.data[0] as f64 - 3.5f64.sqrt()).abs() < 1e-6); // deviations -2 -1 3 0
        assert!(mean.data[1].is_nan() && std.data[1].is_nan());
        let (median, _) = reduce(&s, Reduce::Median);
        assert_eq!(median.data[0], 2.5);
        let (one, spread) = reduce(&s[..1], Reduce::Median);
        assert_eq!((one.data[0], spread.data[0]), (1.0, 0.0));
    }
}
