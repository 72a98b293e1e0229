//! Error quantiles as ETH3D's two-view evaluator computes them.

/// Names and fractions of the accuracy quantiles A50, A90, A95, A99.
pub const ACCURACY_QUANTILES: [(&str, f32); 4] =
    [("a50", 0.5), ("a90", 0.9), ("a95", 0.95), ("a99", 0.99)];

/// The value at index floor(n * q) of the sorted errors, with the product
/// taken in f32 as the reference C++ does (no interpolation). NaN if empty.
pub fn quantile(errors: &[f32], q: f32) -> f64 {
    if errors.is_empty() {
        return f64::NAN;
    }
    let mut sorted = errors.to_vec();
    sorted.sort_unstable_by(|a, b| a.total_cmp(b));
    let idx = ((sorted.len() as f32) * q).floor() as usize;
    sorted[idx.min(sorted.len() - 1)] as f64
}
