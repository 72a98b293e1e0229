//! How well a per-pixel uncertainty (the samples' standard deviation) ranks the
//! errors: the area under the sparsification error curve (AUSE) and Spearman's
//! rank correlation, as in the optical-flow and stereo uncertainty literature
//! (Ilg et al. 2018; Poggi et al. 2020).
//!
//! Sparsification: remove the fraction f of pixels the uncertainty ranks most
//! uncertain and take the EPE of the rest, for f = 0, 1, ..., 99 %. The oracle
//! removes the largest true errors first. AUSE is the mean over those fractions
//! of (curve - oracle), in pixels: 0 is a perfect ranking. `ause_random` is the
//! same for an uninformative ranking (its expected curve is flat at the EPE), so
//! an uncertainty helps only where `ause` < `ause_random`.
//!
//! AUROC: how well the uncertainty separates the pixels with an error above
//! [`AUROC_ERROR_PX`] from the rest, the probability that a random wrong pixel is
//! ranked less sure than a random right one (ties count half): 0.5 is chance, 1 perfect.

/// Removal fractions, in steps of 1 %.
const STEPS: usize = 100;

/// EPE of what is left after removing the top fractions by `key` (descending). Pixels
/// with equal keys cannot be told apart: where a cut falls inside such a block, the
/// block counts with its mean error (the expectation over its orders), so the curve
/// does not depend on where in the image tied pixels sit.
fn curve(errors: &[f32], key: &[f32]) -> Vec<f64> {
    let n = errors.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| key[b].total_cmp(&key[a]));
    // prefix[i]: error of the first i pixels in that order.
    let mut prefix = vec![0f64; n + 1];
    for (i, &o) in order.iter().enumerate() {
        prefix[i + 1] = prefix[i] + errors[o] as f64;
    }
    // Start of the tie block each position belongs to, and its end.
    let mut block_start = vec![0usize; n];
    let mut block_end = vec![0usize; n];
    let mut i = 0;
    while i < n {
        let mut j = i + 1;
        while j < n && key[order[j]] == key[order[i]] {
            j += 1;
        }
        block_start[i..j].fill(i);
        block_end[i..j].fill(j);
        i = j;
    }
    let total = prefix[n];
    (0..STEPS)
        .map(|s| {
            let removed = n * s / STEPS;
            let gone = if removed == 0 {
                0.0
            } else {
                let (b0, b1) = (block_start[removed - 1], block_end[removed - 1]);
                let mean = (prefix[b1] - prefix[b0]) / (b1 - b0) as f64;
                prefix[b0] + (removed - b0) as f64 * mean
            };
            (total - gone) / (n - removed) as f64
        })
        .collect()
}

/// (AUSE, AUSE of a random ranking) of `std` against `errors` (same length, at least one).
pub fn ause(errors: &[f32], std: &[f32]) -> (f64, f64) {
    let oracle = curve(errors, errors);
    let by_std = curve(errors, std);
    let epe = oracle[0];
    let area = |c: &[f64]| c.iter().zip(&oracle).map(|(a, o)| a - o).sum::<f64>() / STEPS as f64;
    (area(&by_std), area(&vec![epe; STEPS]))
}

/// The error, in pixels, above which a pixel counts as wrong for the AUROC.
pub const AUROC_ERROR_PX: f32 = 2.0;

/// AUROC of `uncertainty` for "error > `threshold`" (Mann-Whitney U over the ranks, ties
/// sharing theirs); None when every pixel is on one side.
pub fn auroc(errors: &[f32], uncertainty: &[f32], threshold: f32) -> Option<f64> {
    let r = ranks(uncertainty);
    let wrong: Vec<bool> = errors.iter().map(|&e| e > threshold).collect();
    let n_wrong = wrong.iter().filter(|&&w| w).count() as f64;
    let n_right = errors.len() as f64 - n_wrong;
    if n_wrong == 0.0 || n_right == 0.0 {
        return None;
    }
    let rank_sum: f64 = r
        .iter()
        .zip(&wrong)
        .filter(|(_, &w)| w)
        .map(|(r, _)| r)
        .sum();
    Some((rank_sum - n_wrong * (n_wrong + 1.0) / 2.0) / (n_wrong * n_right))
}

/// Ranks 1..n, ties sharing their mean rank.
fn ranks(v: &[f32]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0f64; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        for k in i..=j {
            r[order[k]] = mean;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation (Pearson's of the ranks); NaN when either is constant.
pub fn spearman(a: &[f32], b: &[f32]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_perfect_ranking_has_zero_ause_and_a_reversed_one_more_than_random() {
        let errors: Vec<f32> = (0..200).map(|i| i as f32 / 10.0).collect();
        let (perfect, random) = ause(&errors, &errors);
        assert_eq!(perfect, 0.0);
        // Oracle after removing the top k of 0..n-1 (step 0.1): mean of the rest = (n-k-1)/20.
        let n = 200usize;
        let want: f64 = (0..STEPS)
            .map(|s| 9.95 - (n - n * s / STEPS - 1) as f64 / 20.0)
            .sum::<f64>()
            / STEPS as f64;
        assert!((random - want).abs() < 1e-6, "{random} vs {want}"); // the errors are f32 tenths
        let reversed: Vec<f32> = errors.iter().map(|e| -e).collect();
        let (worst, _) = ause(&errors, &reversed);
        assert!(worst > random);
    }

    #[test]
    fn tied_uncertainty_counts_as_its_mean() {
        // One constant spread: every cut removes average pixels, the curve is flat at the
        // EPE, so AUSE equals the random ranking's wherever the errors sit.
        let errors: Vec<f32> = (0..100).map(|i| if i < 50 { 0.0 } else { 2.0 }).collect();
        let (ause_flat, random) = ause(&errors, &[1.0; 100]);
        assert!((ause_flat - random).abs() < 1e-12);
        let reversed: Vec<f32> = errors.iter().rev().copied().collect();
        assert!(
            (ause(&reversed, &[1.0; 100]).0 - ause_flat).abs() < 1e-12,
            "no dependence on pixel order"
        );
    }

    #[test]
    fn auroc_of_perfect_reversed_tied_and_one_sided_rankings() {
        let errors = [0.5, 1.0, 3.0, 4.0, 0.0];
        assert_eq!(auroc(&errors, &errors, 2.0), Some(1.0));
        let reversed: Vec<f32> = errors.iter().map(|e| -e).collect();
        assert_eq!(auroc(&errors, &reversed, 2.0), Some(0.0));
        assert_eq!(auroc(&errors, &[1.0; 5], 2.0), Some(0.5), "ties count half");
        // Wrong pixels 3.0, 4.0 ranked by u = [0.1, 0.9, 0.5, 0.8, 0.2]: of the 6 (wrong,
        // right) pairs, 0.5 beats 0.1 and 0.2, 0.8 beats 0.1 and 0.2 -> 4 of 6.
        let u = [0.1, 0.9, 0.5, 0.8, 0.2];
        assert!((auroc(&errors, &u, 2.0).unwrap() - 4.0 / 6.0).abs() < 1e-12);
        assert_eq!(auroc(&errors, &u, 10.0), None, "nothing wrong");
        assert_eq!(auroc(&errors, &u, -1.0), None, "nothing right");
    }

    #[test]
    fn spearman_of_monotone_tied_and_reversed_data() {
        let a = [1.0, 2.0, 3.0, 4.0];
        assert!((spearman(&a, &[10.0, 20.0, 35.0, 100.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&a, &[4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        // Ties share ranks: b ranks 1.5 1.5 3 4 -> rho = 0.9486832980505138 (scipy.stats.spearmanr).
        assert!((spearman(&a, &[1.0, 1.0, 2.0, 3.0]) - 0.9486832980505138).abs() < 1e-12);
        assert!(spearman(&a, &[2.0; 4]).is_nan());
    }
}
