//! Presenting an evaluation: a table for people, JSON and CSV for scripts, an HTML page to
//! look at.

pub mod csv;
pub mod html;
pub mod json;
pub mod table;

use crate::evaluation::metrics::MetricSet;

/// The metric keys of `sets`, each once, in the order they first appear: the columns
/// of a table over several metric sets.
pub fn metric_keys<'a>(sets: impl IntoIterator<Item = &'a MetricSet>) -> Vec<String> {
    let mut keys: Vec<String> = Vec::new();
    for (k, _) in sets.into_iter().flatten() {
        if !keys.contains(k) {
            keys.push(k.clone());
        }
    }
    keys
}
