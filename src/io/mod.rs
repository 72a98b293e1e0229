//! Reading and writing images and disparity maps.
//!
//! Every writer goes through [`atomic::write_atomic`], so a failed write never
//! leaves a half-written file under the target name.

pub mod atomic;
pub mod colormap;
pub mod disparity;
pub mod exr_file;
pub mod image_file;
pub mod kitti_png;
pub mod limits;
pub mod map;
pub mod npy;
pub mod panic_guard;
pub mod paths;
pub mod pfm;
pub mod resize;
pub mod stdout;

pub use disparity::{read_disparity, write_disparity, DispFormat};
pub use image_file::{read_pair, read_rgb, RgbImage};
pub use map::{ColorRange, DisparityMap};
