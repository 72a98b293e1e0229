//! KITTI uint16 disparity PNGs through `io::read_disparity` (the `.png` branch),
//! and `info::describe`, which falls back to reading the PNG as an image.
fn main() {
    let spec = stereoflow::datasets::DatasetSpec::default();
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("input.png", data);
        let _ = stereoflow::io::read_disparity(&path);
        let _ = stereoflow::info::describe(&path, None, &spec);
    });
}
