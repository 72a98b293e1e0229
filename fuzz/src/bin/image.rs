//! PNG/JPEG input images: `io::read_rgb` (what `infer` reads) and `image_size` (what `eval`/`info` read).
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("input.png", data);
        let _ = stereoflow::io::image_file::image_size(&path);
        let _ = stereoflow::io::read_rgb(&path);
    });
}
