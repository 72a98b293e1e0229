//! `eval --merge` parts: `evaluation::merge::merge` on one part (read, every record
//! checked) and on the part given twice (the cross-part checks).
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("part.json", data);
        let _ = stereoflow::evaluation::merge::merge(std::slice::from_ref(&path));
        let _ = stereoflow::evaluation::merge::merge(&[path.clone(), path]);
    });
}
