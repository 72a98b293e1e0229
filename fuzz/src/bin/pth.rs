//! PyTorch zip checkpoints (zip + pickle + storages): `weights::convert::read_checkpoint`.
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("input.pth", data);
        let _ = stereoflow::weights::convert::read_checkpoint(&path);
    });
}
