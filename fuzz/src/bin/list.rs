//! `infer --list` pair lists: `datasets::pairs::pairs_from_list`.
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("pairs.txt", data);
        let _ = stereoflow::datasets::pairs::pairs_from_list(&path);
    });
}
