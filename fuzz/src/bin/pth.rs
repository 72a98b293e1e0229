//! PyTorch zip checkpoints (zip + pickle + storages): `convert::read_checkpoint`.
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("input.pth", data);
        let _ = stereoflow::convert::read_checkpoint(&path);
    });
}
