//! `infer --list` pair lists: `infer::pairs_from_list`.
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("pairs.txt", data);
        let _ = stereoflow::infer::pairs_from_list(&path);
    });
}
