//! `stereoflow convert` on checkpoints written by the PyTorch reference
//! (tests/fixtures/convert/, made by scripts/fixtures/make_fixtures.py).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn stereoflow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stereoflow"))
        .args(args)
        .output()
        .unwrap()
}

fn convert(input: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "convert",
        input.to_str().unwrap(),
        out.to_str().unwrap(),
        "--config",
        "stereoflow-tiny",
    ];
    args.extend_from_slice(extra);
    stereoflow(&args)
}

fn load(path: &Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu).unwrap()
}

/// Every tensor of `got` equals the reference's weights bit for bit (after
/// `to_f32`), and nothing else is stored.
fn assert_equals_reference(got: &Path, f16: bool) {
    let reference = load(&fixture("stereoflow-tiny.weights.safetensors"));
    let converted = load(got);
    let mut names: Vec<&String> = converted.keys().collect();
    names.sort();
    let mut expected: Vec<&String> = reference.keys().collect();
    expected.sort();
    assert_eq!(names, expected, "stored tensor names");
    for (name, want) in &reference {
        let have = converted[name]
            .to_dtype(candle_core::DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let mut want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        if f16 {
            want = want
                .iter()
                .map(|v| half::f16::from_f32(*v).to_f32())
                .collect();
        }
        assert_eq!(converted[name].dims(), reference[name].dims(), "{name}");
        assert!(
            have.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{name} differs"
        );
    }
}

#[test]
fn nested_module_prefixed_checkpoint_equals_the_reference() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("tiny.safetensors");
    let o = convert(&fixture("convert/tiny.pth"), &out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = String::from_utf8_lossy(&o.stdout);
    assert!(report.contains("0 missing, 0 wrong shape"), "{report}");
    assert_equals_reference(&out, false);
    // The config travels in the metadata; `info` shows it.
    let info = stereoflow(&["info", out.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&info.stdout).contains("config:     stereoflow-tiny"));
    let (spec, check) = stereoflow::weights::manifest::check_weights_file(&out).unwrap();
    assert_eq!(spec.name, "stereoflow-tiny");
    assert!(check.ok());
}

#[test]
fn bare_state_dict_and_f16() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("bare.safetensors");
    assert!(convert(&fixture("convert/tiny_bare.pth"), &out, &[])
        .status
        .success());
    assert_equals_reference(&out, false);
    let out16 = d.path().join("half.safetensors");
    let o = convert(&fixture("convert/tiny.pth"), &out16, &["--dtype", "f16"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_equals_reference(&out16, true);
    assert!(
        std::fs::metadata(&out16).unwrap().len() < std::fs::metadata(&out).unwrap().len() * 6 / 10
    );
}

fn expect_refusal(input: &Path, extra: &[&str], needles: &[&str]) {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("x.safetensors");
    let o = convert(input, &out, extra);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    for n in needles {
        assert!(e.contains(n), "report should mention {n:?}: {e}");
    }
    assert_eq!(
        std::fs::read_dir(d.path()).unwrap().count(),
        0,
        "nothing may be written"
    );
}

#[test]
fn missing_tensor_is_reported() {
    expect_refusal(
        &fixture("convert/tiny_missing.pth"),
        &[],
        &["tiny_missing.pth", "1 missing", "fnet.conv2.weight"],
    );
}

#[test]
fn wrong_shape_is_reported() {
    expect_refusal(
        &fixture("convert/tiny_badshape.pth"),
        &[],
        &[
            "1 wrong shape",
            "stage1.classifier.weight: found [1, 4, 3, 3, 2], expected [1, 4, 3, 3, 3]",
        ],
    );
}

#[test]
fn not_a_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let junk = d.path().join("junk.pth");
    std::fs::write(&junk, b"this is not a checkpoint").unwrap();
    expect_refusal(&junk, &[], &["junk.pth", "not a PyTorch checkpoint"]);
    // A zip header with nothing behind it.
    let cut = d.path().join("cut.pth");
    let bytes = std::fs::read(fixture("convert/tiny.pth")).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    expect_refusal(&cut, &[], &["cut.pth"]);
    expect_refusal(
        &d.path().join("absent.pth"),
        &[],
        &["absent.pth", "not found"],
    );
    // Weights for another config.
    let o = stereoflow(&[
        "convert",
        fixture("convert/tiny.pth").to_str().unwrap(),
        "/tmp/never.safetensors",
        "--config",
        "stereoflow-tiny-vit",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing (required)"));
    assert!(!Path::new("/tmp/never.safetensors").exists());
}

#[test]
fn rename_table_is_applied() {
    let d = tempfile::tempdir().unwrap();
    // Renaming a required tensor away makes it missing and the new name unexpected;
    // a prefix rename back restores it; dropping by glob removes it.
    let map = d.path().join("m.toml");
    std::fs::write(
        &map,
        "[exact]\n\"fnet.conv2.weight\" = \"elsewhere.weight\"\n",
    )
    .unwrap();
    expect_refusal(
        &fixture("convert/tiny.pth"),
        &["--map", map.to_str().unwrap()],
        &["fnet.conv2.weight", "elsewhere.weight"],
    );
    std::fs::write(&map, "drop = [\"fnet.*\"]\n").unwrap();
    expect_refusal(
        &fixture("convert/tiny.pth"),
        &["--map", map.to_str().unwrap()],
        &["fnet.conv1.weight"],
    );
    std::fs::write(
        &map,
        "[prefix]\n\"fnet.\" = \"fnet.\"\n\"stage1.classifier.\" = \"stage1.classifier.\"\n",
    )
    .unwrap();
    let out = d.path().join("ok.safetensors");
    assert!(convert(
        &fixture("convert/tiny.pth"),
        &out,
        &["--map", map.to_str().unwrap()]
    )
    .status
    .success());
    assert_equals_reference(&out, false);
    std::fs::write(&map, "bogus = 1\n").unwrap();
    expect_refusal(
        &fixture("convert/tiny.pth"),
        &["--map", map.to_str().unwrap()],
        &["m.toml"],
    );
}

#[test]
fn glob_and_mapping_rules() {
    use stereoflow::weights::convert::{glob_match, Mapping};
    assert!(glob_match("*.norm3.*", "cnet.layer1.0.norm3.weight"));
    assert!(!glob_match("*.norm3.*", "cnet.norm3"));
    assert!(glob_match("depth_head.*", "depth_head.x"));
    assert!(!glob_match("depth_head.*", "xdepth_head.x"));
    assert!(
        glob_match("a*b*c", "abc") && glob_match("a*b*c", "a12b34c") && !glob_match("a*b*c", "acb")
    );
    let m: Mapping = toml::from_str(
        "drop=[\"x.*\"]\n[exact]\n\"a.b\"=\"c.d\"\n[prefix]\n\"p.\"=\"q.\"\n\"p.long.\"=\"r.\"\n",
    )
    .unwrap();
    assert_eq!(m.apply("x.y"), None);
    assert_eq!(m.apply("a.b").as_deref(), Some("c.d"));
    assert_eq!(
        m.apply("p.long.w").as_deref(),
        Some("r.w"),
        "longest prefix wins"
    );
    assert_eq!(m.apply("p.w").as_deref(), Some("q.w"));
    assert_eq!(m.apply("z").as_deref(), Some("z"));
    // The shipped mappings parse.
    for f in ["defom.toml", "dav2.toml"] {
        Mapping::read(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("weights-spec/mappings")
                .join(f),
        )
        .unwrap();
    }
}

/// A tensor that starts past the beginning of its storage (torch's storage_offset) is
/// read, not refused: candle keeps that offset in bytes, the strides in elements.
#[test]
fn tensor_at_a_storage_offset_is_read() {
    let seed = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/pth/bare-f16.pth");
    let tensors = stereoflow::weights::convert::read_checkpoint(&seed).unwrap();
    assert!(!tensors.is_empty());
    assert!(
        tensors
            .iter()
            .any(|(_, t)| t.dtype() == candle_core::DType::F16 && t.dims() == [3]),
        "{:?}",
        tensors
            .iter()
            .map(|(n, t)| (n, t.dims().to_vec()))
            .collect::<Vec<_>>()
    );
}

/// The inverse of a mapping's prefix renames: StereoFlow name -> checkpoint name.
fn checkpoint_name(mapping: &stereoflow::weights::convert::Mapping, name: &str) -> Option<String> {
    mapping
        .prefix
        .iter()
        .filter(|(_, new)| name.starts_with(new.as_str()))
        .max_by_key(|(_, new)| new.len())
        .map(|(old, new)| format!("{old}{}", &name[new.len()..]))
}

/// Published weights are a start: a Depth-Anything-V2 checkpoint (its ViT under its own
/// names, plus a depth head StereoFlow drops), a DEFOM-Stereo checkpoint (the matcher,
/// a ViT of its own and modules StereoFlow drops) and a StereoFlow checkpoint of the
/// new modules only (stage1, dit1, dit2), built here from the reference fixture by the
/// inverse tables, merge into weights equal to the fixture, which run like it.
#[test]
fn published_layouts_merge_with_new_modules_and_run() {
    use candle_core::{Device, Tensor};
    use std::collections::HashMap;
    let d = tempfile::tempdir().unwrap();
    let reference = load(&fixture("stereoflow-tiny-vit.weights.safetensors"));
    let mapping = |name: &str| {
        stereoflow::weights::convert::Mapping::read(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("weights-spec/mappings")
                .join(name),
        )
        .unwrap()
    };
    // DEFOM's table only drops (its shared modules keep their names); DAv2's renames the ViT.
    let dav2_map = mapping("dav2.toml");
    assert!(mapping("defom.toml").prefix.is_empty());
    let new_module = |n: &str| {
        ["stage1.", "dit1.", "dit2."]
            .iter()
            .any(|p| n.starts_with(p))
    };
    let (mut dav2, mut defom, mut new) = (HashMap::new(), HashMap::new(), HashMap::new());
    for (name, t) in &reference {
        if new_module(name) {
            new.insert(name.clone(), t.clone());
            continue;
        }
        match checkpoint_name(&dav2_map, name) {
            // DEFOM's copy of the ViT differs: the DAv2 checkpoint, given first, must win.
            Some(old) => {
                dav2.insert(old, t.clone());
                defom.insert(name.clone(), (t + 1.0).unwrap());
            }
            None => {
                defom.insert(name.clone(), t.clone());
            }
        }
    }
    assert!(
        !dav2.is_empty() && !new.is_empty(),
        "the fixture has a ViT and new modules"
    );
    dav2.insert(
        "depth_head.scratch.output_conv.weight".into(),
        Tensor::zeros((2, 2), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    defom.insert(
        "scale_update_block.gru.convz.weight".into(),
        Tensor::zeros((3,), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let save = |name: &str, map: &HashMap<String, Tensor>| {
        let p = d.path().join(name);
        candle_core::safetensors::save(map, &p).unwrap();
        p
    };
    let (a, b, c) = (
        save("dav2_vits.safetensors", &dav2),
        save("defom.safetensors", &defom),
        save("new.safetensors", &new),
    );
    let out = d.path().join("merged.safetensors");
    let maps = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights-spec/mappings");
    let (ma, mb) = (maps.join("dav2.toml"), maps.join("defom.toml"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    // A forgotten OUT would make the last checkpoint the output: refused, nothing touched.
    let before = std::fs::read(&c).unwrap();
    let o = stereoflow(&[
        "convert",
        &s(&a),
        &s(&b),
        &s(&c),
        "--config",
        "stereoflow-tiny-vit",
    ]);
    assert!(
        !o.status.success()
            && String::from_utf8_lossy(&o.stderr).contains("refusing to replace it"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(std::fs::read(&c).unwrap(), before);
    let o = stereoflow(&[
        "convert",
        &s(&a),
        &s(&d.path().join("x.pth")),
        "--config",
        "stereoflow-tiny-vit",
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains(".safetensors"));
    // One checkpoint alone is not a model: the new modules are missing.
    let o = stereoflow(&[
        "convert",
        &s(&b),
        &s(&out),
        "--config",
        "stereoflow-tiny-vit",
        "--map",
        &s(&mb),
    ]);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("221 missing"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = stereoflow(&[
        "convert",
        &s(&a),
        &s(&b),
        &s(&c),
        &s(&out),
        "--config",
        "stereoflow-tiny-vit",
        "--map",
        &s(&ma),
        "--map",
        &s(&mb),
        "--map",
        "-",
    ]);
    let report = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        report.contains("stage1.*: 159 from source 3")
            && report.contains("1 dropped by its mapping"),
        "{report}"
    );
    let merged = load(&out);
    assert_eq!(merged.len(), reference.len());
    for (name, t) in &reference {
        let same = merged[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            == t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(same, "{name} differs from the fixture");
    }
    // Where each tensor came from is kept in the file.
    let header = stereoflow::weights::manifest::read_safetensors_header(&out).unwrap();
    let prov: serde_json::Value = serde_json::from_str(&header.metadata["provenance"]).unwrap();
    for (name, from) in prov.as_object().unwrap() {
        let want = if new_module(name) {
            "new.safetensors"
        } else if name.contains("depth_anything.pretrained.") {
            "dav2_vits.safetensors"
        } else {
            "defom.safetensors"
        };
        assert_eq!(from, want, "{name}");
    }
    assert_eq!(prov.as_object().unwrap().len(), reference.len());
    // And the merged weights run exactly like the fixture.
    let (l, r) = (d.path().join("l.png"), d.path().join("r.png"));
    let img = |p: &Path, k: u32| {
        image::RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([((x * 5 + y * k) % 256) as u8, (y * 3 % 256) as u8, 90])
        })
        .save(p)
        .unwrap()
    };
    img(&l, 7);
    img(&r, 11);
    for (w, name) in [
        (s(&out), "merged"),
        (
            s(&fixture("stereoflow-tiny-vit.weights.safetensors")),
            "fixture",
        ),
    ] {
        let o = stereoflow(&[
            "--quiet",
            "infer",
            &s(&l),
            &s(&r),
            "-o",
            &s(&d.path().join(name)),
            "--weights",
            &w,
            "--format",
            "pfm",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |name: &str| {
        stereoflow::io::read_disparity(&d.path().join(name).join("l.pfm"))
            .unwrap()
            .data
    };
    assert_eq!(read("merged"), read("fixture"));
}

/// The sampler settings (and any other) a converted file stores are kept when it is
/// converted again with --config: the model is the same before and after.
#[test]
fn reconverting_keeps_the_stored_config() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let shipped = root.join("weights/stereoflow-tiny.safetensors");
    let d = tempfile::tempdir().unwrap();
    let again = d.path().join("again.safetensors");
    let o = convert(&shipped, &again, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = String::from_utf8_lossy(&o.stdout);
    assert!(report.contains("sampler.sigma_max = 0.25"), "{report}");
    let config = |p: &Path| -> serde_json::Value {
        let b = std::fs::read(p).unwrap();
        let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        let h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
        serde_json::from_str(h["__metadata__"]["config"].as_str().unwrap()).unwrap()
    };
    assert_eq!(config(&again)["sampler"], config(&shipped)["sampler"]);
}
