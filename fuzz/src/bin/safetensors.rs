//! safetensors headers and tensor tables: the in-memory header parser and the
//! weights check (`infer --weights`), `info` on a .safetensors file, and
//! `convert`'s safetensors input (`read_checkpoint`, which loads the tensors).
fn main() {
    let spec = stereoflow::datasets::DatasetSpec::default();
    afl::fuzz!(|data: &[u8]| {
        if let Ok(h) = stereoflow::weights::manifest::safetensors_header_of_buffer(data, "input.safetensors") {
            let _ = stereoflow::weights::manifest::check_weights_header(h, "input.safetensors");
        }
        let path = stereoflow_fuzz::write_input("input.safetensors", data);
        let _ = stereoflow::weights::manifest::check_weights_file(&path);
        let _ = stereoflow::info::describe(&path, None, &spec);
        let _ = stereoflow::weights::convert::read_checkpoint(&path);
    });
}
