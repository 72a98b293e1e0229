//! Scoring disparity against ground truth: the metrics and the benchmarks' protocols, the
//! results of a run and their exact merge over shards, and their presentation (table, JSON,
//! CSV, HTML, error maps).

pub mod error_map;
pub mod merge;
pub mod metrics;
pub mod report;
pub mod scores;
