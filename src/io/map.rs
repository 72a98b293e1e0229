//! The map type every format reads and writes, and the colour map's value range.

/// A single-channel f32 map, rows top to bottom. Unknown or invalid pixels are
/// non-finite (+inf when read from a format that marks them, e.g. KITTI's 0).
#[derive(Clone, Debug, PartialEq)]
pub struct DisparityMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl DisparityMap {
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width * height,
            "disparity buffer does not match its size"
        );
        Self {
            width,
            height,
            data,
        }
    }

    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Self::new(width, height, vec![value; width * height])
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    #[inline]
    pub fn set(&mut self, x: usize, y: usize, v: f32) {
        self.data[y * self.width + x] = v;
    }

    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
}

/// Value range of the colour map: fixed, or robust percentiles of the map.
#[derive(Clone, Copy, Debug, Default)]
pub struct ColorRange {
    pub vmin: Option<f32>,
    pub vmax: Option<f32>,
}
