//! The weights contract and the files that carry it: the configs and tensor manifests of
//! weights-spec/, safetensors headers, PyTorch checkpoints, and `convert` between them.

pub mod convert;
pub mod manifest;
pub mod pth;
