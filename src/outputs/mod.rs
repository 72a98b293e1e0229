//! What a run writes: where each output may go (inside `-o`, never over an input), the files
//! of a pair, depth and point clouds, and the layouts the benchmark servers take.

pub mod depth;
pub mod files;
pub mod plan;
pub mod submission;
