//! `convert --map` rename tables (TOML): `Mapping::read`, then `apply` to a few names
//! (the glob matcher runs on the patterns the file holds).
fn main() {
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("mapping.toml", data);
        if let Ok(m) = stereoflow::weights::convert::Mapping::read(&path) {
            for name in ["module.fnet.conv1.weight", "", "a*b", "stage1.gru.0.convz.bias"] {
                let _ = m.apply(name);
            }
            for p in m.drop.iter().chain(m.exact.keys()).chain(m.prefix.keys()) {
                let _ = m.apply(p);
            }
        }
    });
}
