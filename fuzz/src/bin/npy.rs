//! NumPy .npy disparity maps through `io::read_disparity` (extension dispatch, as `eval`/`info` read them).
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("input.npy", data);
        let _ = stereoflow::io::read_disparity(&path);
    });
}
