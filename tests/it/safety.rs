//! Hostile and unlucky input, one test per case: outputs never land outside `-o` or over an
//! input, crafted files give one clear error (never a panic or abort), broken
//! pipes and full disks, interruption, and the memory guard. Every crafted
//! file is built here.

use crate::common::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn weights() -> String {
    root()
        .join("tests/fixtures/stereoflow-tiny.weights.safetensors")
        .to_string_lossy()
        .into_owned()
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stereoflow"))
}

fn stereoflow(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Fast engine settings for the fixture weights.
const FAST: [&str; 6] = ["--iters", "1,1", "--steps", "1", "--format", "pfm"];

fn infer(args: &[&str]) -> Output {
    let w = weights();
    let mut all = vec!["--quiet", "infer", "--weights", &w];
    all.extend_from_slice(&FAST[..4]);
    all.extend_from_slice(args);
    stereoflow(&all)
}

fn pair(dir: &Path) -> (PathBuf, PathBuf) {
    let (l, r) = (dir.join("left.png"), dir.join("right.png"));
    write_rgb(&l, 40, 30);
    write_rgb(&r, 40, 30);
    (l, r)
}

/// Exit 1 with exactly one `error:` line that contains every one of `names`.
fn assert_one_error(out: &Output, names: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(1),
        "exit status {:?}, stderr: {stderr}",
        out.status
    );
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line expected: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    for n in names {
        assert!(lines[0].contains(n), "error should contain {n:?}: {stderr}");
    }
    stderr
}

/// Every file below `dir`, relative to it.
fn files_below(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                out.push(p.strip_prefix(base).unwrap().to_string_lossy().into_owned());
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}

// ---- outputs inside -o ----

#[test]
fn list_with_absolute_and_parent_paths_writes_inside_the_output_folder() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = pair(&d.path().join("data/a"));
    let lists = d.path().join("lists");
    std::fs::create_dir_all(&lists).unwrap();
    let list = lists.join("pairs.txt");
    // One absolute line, one reaching up out of the list's folder.
    std::fs::write(
        &list,
        format!(
            "{} {}\n../data/a/left.png ../data/a/right.png\n",
            s(&l),
            s(&r)
        ),
    )
    .unwrap();
    let out = d.path().join("out");
    let o = infer(&["--list", s(&list), "-o", s(&out), "--format", "pfm"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let abs_id = l
        .with_extension("pfm")
        .to_string_lossy()
        .trim_start_matches('/')
        .to_string();
    assert_eq!(files_below(&out), {
        let mut v = vec![abs_id, "data/a/left.pfm".to_string()];
        v.sort();
        v
    });
    assert!(
        !l.with_extension("pfm").exists(),
        "nothing beside the input"
    );
}

#[test]
fn explicit_ids_that_escape_are_refused() {
    let d = tempfile::tempdir().unwrap();
    pair(&d.path().join("a"));
    let out = d.path().join("out");
    for id in ["../../x", "/tmp/x", "a/../../x"] {
        let list = d.path().join("pairs.txt");
        std::fs::write(&list, format!("a/left.png a/right.png {id}\n")).unwrap();
        let o = infer(&["--list", s(&list), "-o", s(&out)]);
        assert_one_error(
            &o,
            &[
                "pairs.txt",
                "line 1",
                "outputs must stay inside the output folder",
            ],
        );
        assert!(!out.exists(), "nothing written for {id}");
    }
}

#[test]
fn globs_outside_root_and_folder_dataset_write_inside_the_output_folder() {
    let d = tempfile::tempdir().unwrap();
    pair(&d.path().join("elsewhere/s1"));
    let rootdir = d.path().join("root");
    std::fs::create_dir_all(&rootdir).unwrap();
    let l = format!("{}/../elsewhere/*/left.png", rootdir.display());
    let r = format!("{}/../elsewhere/*/right.png", rootdir.display());
    for dataset in [None, Some("folder")] {
        let out = d.path().join(format!("out-{}", dataset.unwrap_or("globs")));
        let mut args = vec![
            "--left",
            &l,
            "--right",
            &r,
            "--root",
            s(&rootdir),
            "-o",
            s(&out),
        ];
        if let Some(ds) = dataset {
            args.extend(["--dataset", ds]);
        }
        let o = infer(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let files = files_below(&out);
        assert_eq!(files.len(), 2, "{files:?}");
        assert!(
            files.iter().all(|f| f.starts_with("elsewhere/s1/left.")),
            "{files:?}"
        );
    }
    assert_eq!(
        files_below(&d.path().join("elsewhere")),
        ["s1/left.png", "s1/right.png"]
    );
}

#[test]
fn eval_save_dir_stays_inside() {
    let d = tempfile::tempdir().unwrap();
    let (l, _) = pair(&d.path().join("elsewhere/s1"));
    write_pfm(
        &d.path().join("elsewhere/s1/gt.pfm"),
        &map_from_fn(40, 30, |_, _| 3.0),
    );
    let rootdir = d.path().join("root");
    std::fs::create_dir_all(&rootdir).unwrap();
    let pat = |name: &str| format!("{}/../elsewhere/*/{name}", rootdir.display());
    let save = d.path().join("save");
    let w = weights();
    let (gl, gr, gg) = (pat("left.png"), pat("right.png"), pat("gt.pfm"));
    let o = stereoflow(&[
        "--quiet",
        "eval",
        "--dataset",
        "folder",
        "--root",
        s(&rootdir),
        "--left",
        &gl,
        "--right",
        &gr,
        "--gt",
        &gg,
        "--weights",
        &w,
        "--iters",
        "1,1",
        "--steps",
        "1",
        "--save-dir",
        s(&save),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(files_below(&save), ["elsewhere/s1/left.pfm"]);
    assert!(!l.with_extension("pfm").exists());
}

#[test]
fn png16_output_never_replaces_the_left_image() {
    let d = tempfile::tempdir().unwrap();
    let scene = d.path().join("scene");
    let (l, _) = pair(&scene);
    let before = std::fs::read(&l).unwrap();
    // -o pointing at the input folder ...
    let o = infer(&[
        s(&l),
        s(&scene.join("right.png")),
        "-o",
        s(&scene),
        "--format",
        "png16",
    ]);
    assert_one_error(&o, &["left.png", "would replace the input"]);
    // ... and the default output folder (.) run inside it.
    let w = weights();
    let o = bin()
        .current_dir(&scene)
        .args([
            "--quiet",
            "infer",
            "left.png",
            "right.png",
            "--weights",
            &w,
            "--iters",
            "1,1",
            "--steps",
            "1",
            "--format",
            "png16",
        ])
        .output()
        .unwrap();
    assert_one_error(&o, &["left.png", "would replace the input"]);
    // ... and an exact output file naming the input.
    let o = infer(&[
        s(&l),
        s(&scene.join("right.png")),
        "-o",
        s(&scene.join("right.png")),
    ]);
    assert_one_error(&o, &["right.png", "would replace the input"]);
    assert_eq!(std::fs::read(&l).unwrap(), before, "input untouched");
    assert_eq!(files_below(&scene), ["left.png", "right.png"]);
}

#[test]
fn ids_equal_after_normalisation_are_duplicates() {
    let d = tempfile::tempdir().unwrap();
    pair(&d.path().join("a"));
    std::fs::copy(d.path().join("a/left.png"), d.path().join("a.png")).unwrap();
    let list = d.path().join("pairs.txt");
    let out = d.path().join("out");
    for text in [
        "a/left.png a/right.png a\na/left.png a/right.png ./a\n",
        "a.png a/right.png\n./a.png a/right.png\n",
    ] {
        std::fs::write(&list, text).unwrap();
        let o = infer(&["--list", s(&list), "-o", s(&out)]);
        assert_one_error(&o, &["\"a\"", "overwrite"]);
        assert!(!out.exists());
    }
    // Different ids whose files collide (a.color.png from two formats) are refused too.
    std::fs::write(
        &list,
        "a/left.png a/right.png a\na/left.png a/right.png a.color\n",
    )
    .unwrap();
    let o = infer(&["--list", s(&list), "-o", s(&out), "--format", "png16,color"]);
    assert_one_error(&o, &["a.color.png", "two outputs"]);
}

#[cfg(unix)]
#[test]
fn special_files_are_written_through_never_replaced() {
    use std::os::unix::fs::FileTypeExt;
    let d = tempfile::tempdir().unwrap();
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    let args = |json: &str| -> Vec<String> {
        [
            "--quiet",
            "eval",
            "--dataset",
            "kitti2015",
            "--root",
            s(&rootk),
            "--pred-dir",
            s(&pred),
            "--json",
            json,
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    // A symbolic link at the output's name is replaced by the result: the file it points to,
    // which may lie anywhere, keeps its content.
    let target = d.path().join("real.json");
    std::fs::write(&target, "old").unwrap();
    let link = d.path().join("link.json");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let o = bin().args(args(s(&link))).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::symlink_metadata(&link).unwrap().is_file());
    assert!(std::fs::read_to_string(&link)
        .unwrap()
        .contains("\"dataset\""));
    assert_eq!(std::fs::read_to_string(&target).unwrap(), "old");
    // A FIFO is written through: a reader gets the JSON, the FIFO stays a FIFO.
    let fifo = d.path().join("fifo.json");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let reader = {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::read_to_string(fifo).unwrap())
    };
    let o = bin().args(args(s(&fifo))).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(reader.join().unwrap().contains("\"dataset\""));
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
    // A full device is an error, and the device node is still a device.
    if Path::new("/dev/full").exists() {
        let o = bin().args(args("/dev/full")).output().unwrap();
        assert_one_error(&o, &["/dev/full", "No space left"]);
        assert!(std::fs::symlink_metadata("/dev/full")
            .unwrap()
            .file_type()
            .is_char_device());
    }
}

/// A one-frame KITTI 2015 folder with an exact prediction.
fn kitti_one(root: &Path, pred: &Path) {
    let gt = map_from_fn(6, 3, |x, _| 10.0 + x as f32);
    write_kitti_frame(root, "000000_10.png", &gt);
    write_pfm(&pred.join("training/image_2/000000_10.pfm"), &gt);
}

#[test]
fn failing_csv_leaves_no_json() {
    let d = tempfile::tempdir().unwrap();
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    let json = d.path().join("r.json");
    let blocker = d.path().join("file");
    std::fs::write(&blocker, "x").unwrap();
    let csv = blocker.join("r.csv"); // its folder is a file: cannot be created
    let o = stereoflow(&[
        "--quiet",
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        s(&rootk),
        "--pred-dir",
        s(&pred),
        "--json",
        s(&json),
        "--csv",
        s(&csv),
    ]);
    assert_one_error(&o, &["file"]);
    assert!(
        !json.exists(),
        "the JSON must not be written when the CSV fails"
    );
}

#[test]
fn failed_infer_leaves_no_empty_output_folder() {
    let d = tempfile::tempdir().unwrap();
    let (l, _) = pair(d.path());
    let small = d.path().join("small.png");
    write_rgb(&small, 20, 30);
    let out = d.path().join("new/out");
    let o = infer(&[s(&l), s(&small), "-o", s(&out)]);
    assert_one_error(&o, &["small.png", "does not match"]);
    assert!(
        !d.path().join("new").exists(),
        "the folders this run created are gone"
    );
}

// ---- crafted files ----

#[test]
fn calib_ndisp_must_be_positive() {
    let d = tempfile::tempdir().unwrap();
    let scene = d.path().join("trainingQ/Scene");
    write_rgb(&scene.join("im0.png"), 8, 4);
    write_rgb(&scene.join("im1.png"), 8, 4);
    let gt = map_from_fn(8, 4, |_, _| 2.0);
    write_pfm(&scene.join("disp0GT.pfm"), &gt);
    write_gray8(&scene.join("mask0nocc.png"), 8, 4, |_, _| 255);
    write_pfm(&d.path().join("pred/trainingQ/Scene/im0.pfm"), &gt);
    for bad in ["-5", "nan", "0", "inf"] {
        std::fs::write(
            scene.join("calib.txt"),
            format!("cam0=[1 0 0; 0 1 0; 0 0 1]\nndisp={bad}\n"),
        )
        .unwrap();
        let o = stereoflow(&[
            "--quiet",
            "eval",
            "--dataset",
            "middlebury",
            "--root",
            s(d.path()),
            "--pred-dir",
            s(&d.path().join("pred")),
        ]);
        assert_one_error(&o, &["calib.txt", "ndisp"]);
    }
}

/// An EXR file whose header claims `w x h`: a real 1x1 file with its windows patched.
fn exr_claiming(path: &Path, w: i32, h: i32, pad_to: usize) {
    let small = path.with_extension("small.exr");
    stereoflow::io::exr_file::write_exr(&small, &map_from_fn(1, 1, |_, _| 1.0)).unwrap();
    let mut bytes = std::fs::read(&small).unwrap();
    std::fs::remove_file(&small).unwrap();
    for name in [&b"dataWindow\0box2i\0"[..], &b"displayWindow\0box2i\0"[..]] {
        let at = bytes
            .windows(name.len())
            .position(|win| win == name)
            .expect("window attribute")
            + name.len()
            + 4;
        bytes[at + 8..at + 12].copy_from_slice(&(w - 1).to_le_bytes());
        bytes[at + 12..at + 16].copy_from_slice(&(h - 1).to_le_bytes());
    }
    bytes.resize(pad_to.max(bytes.len()), 0);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn exr_claiming_a_huge_size_is_refused_and_skippable() {
    let d = tempfile::tempdir().unwrap();
    let huge = d.path().join("huge.exr");
    exr_claiming(&huge, 100_000, 100_000, 800_000);
    let o = stereoflow(&["info", s(&huge)]);
    assert_one_error(&o, &["huge.exr"]);
    // In a benchmark run under --skip-missing the bad prediction is skipped, not fatal.
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    write_kitti_frame(
        &rootk,
        "000001_10.png",
        &map_from_fn(6, 3, |x, _| 10.0 + x as f32),
    );
    exr_claiming(
        &pred.join("training/image_2/000001_10.exr"),
        100_000,
        100_000,
        800_000,
    );
    let o = stereoflow(&[
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        s(&rootk),
        "--pred-dir",
        s(&pred),
        "--skip-missing",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("skipped training/image_2/000001_10") && stderr.contains("000001_10.exr"),
        "{stderr}"
    );
}

#[test]
fn huge_claims_in_pfm_npy_and_png_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let pfm = d.path().join("huge.pfm");
    std::fs::write(&pfm, b"Pf\n100000 100000\n-1\n\0\0\0\0").unwrap();
    assert_one_error(&stereoflow(&["info", s(&pfm)]), &["huge.pfm"]);
    let npy = d.path().join("huge.npy");
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    std::fs::write(&npy, bytes).unwrap();
    assert_one_error(&stereoflow(&["info", s(&npy)]), &["huge.npy"]);
    // A PNG header claiming 100000 x 100000 (IHDR patched; the CRC check may fire first).
    let png = d.path().join("huge.png");
    write_rgb(&png, 4, 4);
    let mut bytes = std::fs::read(&png).unwrap();
    bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    std::fs::write(&png, bytes).unwrap();
    let o = infer(&[s(&png), s(&png), "-o", s(&d.path().join("out"))]);
    assert_one_error(&o, &["huge.png"]);
}

#[test]
fn truncated_png_is_reported_by_info() {
    let d = tempfile::tempdir().unwrap();
    let png = d.path().join("cut.png");
    write_rgb(&png, 64, 64);
    let bytes = std::fs::read(&png).unwrap();
    std::fs::write(&png, &bytes[..bytes.len() / 2]).unwrap();
    assert_one_error(&stereoflow(&["info", s(&png)]), &["cut.png"]);
}

/// A safetensors file with one tensor entry as given (data is `data_len` zero bytes).
fn safetensors_with(path: &Path, entry: &str, data_len: usize) {
    let header = format!("{{\"t\":{entry}}}");
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header.as_bytes());
    bytes.resize(bytes.len() + data_len, 0);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn safetensors_size_mismatch_names_the_tensor() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("w.safetensors");
    safetensors_with(&p, r#"{"dtype":"F32","shape":[4],"data_offsets":[0,8]}"#, 8);
    assert_one_error(
        &stereoflow(&["info", s(&p)]),
        &["w.safetensors", "\"t\"", "16 bytes", "8 bytes"],
    );
    // A shape whose element count overflows is refused, not wrapped into a small count.
    safetensors_with(
        &p,
        r#"{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,8]}"#,
        8,
    );
    assert_one_error(
        &stereoflow(&["info", s(&p)]),
        &["w.safetensors", "\"t\"", "more than 2^64"],
    );
    // The same through --weights.
    let (l, r) = pair(d.path());
    let o = stereoflow(&[
        "infer",
        s(&l),
        s(&r),
        "--weights",
        s(&p),
        "-o",
        s(&d.path().join("out")),
    ]);
    assert_one_error(&o, &["w.safetensors", "\"t\""]);
}

/// The fixture checkpoint with its entries changed by `edit` (name, bytes) -> Some(new bytes) or None to drop.
fn pth_variant(path: &Path, edit: impl Fn(&str, &[u8]) -> Option<Vec<u8>>) {
    use std::io::Read;
    let src = std::fs::File::open(root().join("tests/fixtures/convert/tiny.pth")).unwrap();
    let mut zin = zip::ZipArchive::new(src).unwrap();
    let mut zout = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..zin.len() {
        let mut e = zin.by_index(i).unwrap();
        let name = e.name().unwrap().to_string();
        let mut bytes = Vec::new();
        e.read_to_end(&mut bytes).unwrap();
        if let Some(new) = edit(&name, &bytes) {
            zout.start_file(name, opts).unwrap();
            zout.write_all(&new).unwrap();
        }
    }
    zout.finish().unwrap();
}

fn convert(pth: &Path, out: &Path) -> Output {
    stereoflow(&["convert", s(pth), s(out), "--config", "stereoflow-tiny"])
}

#[test]
fn broken_checkpoints_say_what_is_wrong() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("w.safetensors");
    let p = d.path().join("bad.pth");
    // A truncated pickle.
    pth_variant(&p, |n, b| {
        Some(if n.ends_with("data.pkl") {
            b[..b.len() / 2].to_vec()
        } else {
            b.to_vec()
        })
    });
    let e = assert_one_error(&convert(&p, &out), &["bad.pth", "data.pkl", "truncated"]);
    assert!(!e.contains("no tensors found"), "{e}");
    // A storage missing from the archive.
    let first_storage = |n: &str| n.contains("/data/") && !n.ends_with(".pkl");
    let dropped = std::sync::Mutex::new(None::<String>);
    pth_variant(&p, |n, b| {
        let mut d = dropped.lock().unwrap();
        if first_storage(n) && d.is_none() {
            *d = Some(n.to_string());
            None
        } else {
            Some(b.to_vec())
        }
    });
    let name = dropped.lock().unwrap().clone().unwrap();
    assert_one_error(
        &convert(&p, &out),
        &["bad.pth", "missing from the archive", &name],
    );
    // A storage of 4 bytes under a larger tensor.
    pth_variant(&p, |n, b| {
        Some(if first_storage(n) {
            b[..4.min(b.len())].to_vec()
        } else {
            b.to_vec()
        })
    });
    assert_one_error(&convert(&p, &out), &["bad.pth", "holds 4"]);
    assert!(!out.exists());
}

#[test]
fn deeply_nested_pickle_is_refused_not_a_stack_overflow() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("w.safetensors");
    let p = d.path().join("deep.pth");
    // 200000 nested lists, on the stack ...
    let mut stack_nested = b"\x80\x02".to_vec();
    stack_nested.extend(std::iter::repeat_n(b']', 200_000));
    stack_nested.extend(std::iter::repeat_n(b'a', 199_999));
    stack_nested.push(b'.');
    // ... and through the memo, where the stack stays shallow.
    let mut memo_nested = b"\x80\x02]q\x00".to_vec();
    for _ in 0..200_000 {
        memo_nested.extend(b"0]h\x00aq\x00");
    }
    memo_nested.push(b'.');
    for program in [stack_nested, memo_nested] {
        pth_variant(&p, |n, b| {
            Some(if n.ends_with("data.pkl") {
                program.clone()
            } else {
                b.to_vec()
            })
        });
        assert_one_error(&convert(&p, &out), &["deep.pth", "levels deep"]);
    }
}

// ---- standard output ----

#[cfg(unix)]
#[test]
fn closed_pipe_ends_quietly_and_full_disk_is_an_error() {
    use std::os::unix::process::ExitStatusExt;
    let d = tempfile::tempdir().unwrap();
    let pfm = d.path().join("m.pfm");
    write_pfm(&pfm, &map_from_fn(8, 4, |x, _| x as f32));
    // A pipe whose reader is closed before the child even starts (closing it after the
    // spawn races with the child's write on a loaded machine).
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = bin()
        .args(["info", s(&pfm)])
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.is_empty(), "quiet: {stderr}");
    assert!(
        out.status.signal() == Some(13) || out.status.code() == Some(141),
        "{:?}",
        out.status
    );
    // Standard output on a full disk.
    if Path::new("/dev/full").exists() {
        let full = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap();
        let out = bin().args(["info", s(&pfm)]).stdout(full).output().unwrap();
        assert_one_error(&out, &["standard output", "No space left"]);
    }
}

// ---- interruption ----

#[cfg(unix)]
#[test]
fn sigint_removes_the_temporary_file_and_skip_existing_clears_stale_ones() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    let list = data.join("pairs.txt");
    let mut text = String::new();
    for i in 0..80 {
        pair(&data.join(format!("p{i}")));
        text += &format!("p{i}/left.png p{i}/right.png p{i}\n");
    }
    std::fs::write(&list, text).unwrap();
    let out = d.path().join("out");
    let w = weights();
    // A stale temporary file of an earlier interrupted run.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join(".p3.pfm.AbC123.tmp"), vec![0u8; 1000]).unwrap();
    std::fs::write(out.join(".unrelated.tmp"), "keep").unwrap();
    let args = [
        "infer",
        "--list",
        s(&list),
        "-o",
        s(&out),
        "--weights",
        &w,
        "--format",
        "pfm,exr,npy,color",
        "--iters",
        "8,8",
    ];
    let mut resume = args.to_vec();
    resume.push("--skip-existing");
    let child = bin().args(&resume).stderr(Stdio::piped()).spawn().unwrap();
    // Interrupt once a few pairs are done.
    let t0 = std::time::Instant::now();
    while files_below(&out)
        .iter()
        .filter(|f| f.ends_with(".pfm"))
        .count()
        < 2
        && t0.elapsed().as_secs() < 60
    {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(
        !out.join(".p3.pfm.AbC123.tmp").exists(),
        "--skip-existing clears stale temporary files"
    );
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(130), "{stderr}");
    let done: usize = stderr
        .lines()
        .find_map(|l| {
            l.strip_prefix("interrupted (SIGINT): ")
                .and_then(|r| r.split_whitespace().next())
                .and_then(|n| n.parse().ok())
        })
        .unwrap_or_else(|| panic!("no interruption line: {stderr}"));
    let files = files_below(&out);
    let temps: Vec<&String> = files
        .iter()
        .filter(|f| f.ends_with(".tmp") && !f.contains("unrelated"))
        .collect();
    assert!(temps.is_empty(), "temporary files left: {temps:?}");
    assert!(
        files.iter().filter(|f| f.ends_with(".pfm")).count() >= done,
        "{files:?} vs {done}"
    );
    assert!(done < 80, "interrupted before the end");
    assert!(
        out.join(".unrelated.tmp").exists(),
        "only this tool's temporary files are removed"
    );
    // SIGTERM says 143 (a fresh folder, signalled once its first pair is written).
    let out2 = d.path().join("out2");
    let child = bin()
        .args([
            "infer",
            "--list",
            s(&list),
            "-o",
            s(&out2),
            "--weights",
            &w,
            "--format",
            "pfm,exr,npy,color",
            "--iters",
            "8,8",
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while files_below(&out2)
        .iter()
        .filter(|f| f.ends_with(".pfm"))
        .count()
        < 1
        && t0.elapsed().as_secs() < 60
    {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let o = child.wait_with_output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(143),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

// ---- memory guard ----

#[test]
fn a_pair_too_large_for_the_memory_limit_is_refused_up_front() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = (d.path().join("l.png"), d.path().join("r.png"));
    write_rgb(&l, 2964, 1988);
    write_rgb(&r, 2964, 1988);
    let out = d.path().join("out");
    let t = std::time::Instant::now();
    let o = stereoflow(&["infer", s(&l), s(&r), "-o", s(&out), "--max-memory", "1G"]);
    assert_one_error(
        &o,
        &["l.png", "2964x1988", "GiB", "--max-memory", "--scale"],
    );
    assert!(t.elapsed().as_secs() < 30, "refused before model work");
    assert!(!out.exists());
}

/// A zip archive of one stored entry whose headers claim `claimed` uncompressed bytes.
fn zip_claiming(path: &Path, name: &str, data: &[u8], claimed: u32) {
    let crc = crc32(data);
    let mut out = Vec::new();
    let header = |sig: u32, central: bool| -> Vec<u8> {
        let mut b = sig.to_le_bytes().to_vec();
        if central {
            b.extend(20u16.to_le_bytes()); // version made by
        }
        b.extend(20u16.to_le_bytes()); // version needed
        b.extend(0u16.to_le_bytes()); // flags
        b.extend(0u16.to_le_bytes()); // stored
        b.extend([0u8; 4]); // time, date
        b.extend(crc.to_le_bytes());
        b.extend((data.len() as u32).to_le_bytes());
        b.extend(claimed.to_le_bytes());
        b.extend((name.len() as u16).to_le_bytes());
        b.extend(0u16.to_le_bytes()); // extra
        if central {
            b.extend([0u8; 8]); // comment len, disk, internal attrs
            b.extend([0u8; 4]); // external attrs
            b.extend(0u32.to_le_bytes()); // local header offset
        }
        b.extend(name.as_bytes());
        b
    };
    out.extend(header(0x0403_4b50, false));
    out.extend(data);
    let cd_start = out.len() as u32;
    out.extend(header(0x0201_4b50, true));
    let cd_len = out.len() as u32 - cd_start;
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0u8; 4]);
    out.extend(1u16.to_le_bytes());
    out.extend(1u16.to_le_bytes());
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_start.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    std::fs::write(path, out).unwrap();
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

#[test]
fn checkpoint_claiming_a_huge_pickle_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bomb.pth");
    zip_claiming(&p, "archive/data.pkl", b"\x80\x02}q\x00.", 0xFFFF_FFF0);
    let out = d.path().join("w.safetensors");
    let e = assert_one_error(&convert(&p, &out), &["bomb.pth", "data.pkl"]);
    assert!(!e.contains("no tensors found"), "{e}");
}

// ---- outputs never over an input, never through a link ----

fn eval_kitti(rootk: &Path, pred: &Path, extra: &[&str]) -> Output {
    let mut all = vec![
        "--quiet",
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        s(rootk),
        "--pred-dir",
        s(pred),
    ];
    all.extend_from_slice(extra);
    stereoflow(&all)
}

#[test]
fn eval_results_never_replace_a_prediction() {
    let d = tempfile::tempdir().unwrap();
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    let p = pred.join("training/image_2/000000_10.pfm");
    let before = std::fs::read(&p).unwrap();
    for flag in ["--json", "--csv"] {
        let o = eval_kitti(&rootk, &pred, &[flag, s(&p)]);
        assert_one_error(&o, &["000000_10.pfm", "would replace the input"]);
        assert_eq!(std::fs::read(&p).unwrap(), before, "{flag}");
    }
}

#[test]
fn eval_results_on_standard_output() {
    let d = tempfile::tempdir().unwrap();
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    // `-` and `/dev/stdout` both reach the pipe that output() reads; the table moves to
    // standard error so the JSON stays parseable.
    for name in ["-", "/dev/stdout"] {
        let o = bin()
            .args(["eval", "--dataset", "kitti2015", "--root", s(&rootk)])
            .args(["--pred-dir", s(&pred), "--json", name])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.trim_start().starts_with('{'), "{name}: {out}");
        assert!(out.trim_end().ends_with('}'), "{name}: {out}");
        assert!(!Path::new("-").exists());
    }
}

#[cfg(unix)]
#[test]
fn links_inside_the_output_folder_lead_nowhere_outside_it() {
    let d = tempfile::tempdir().unwrap();
    pair(&d.path().join("a"));
    let (out, elsewhere) = (d.path().join("out"), d.path().join("elsewhere"));
    std::fs::create_dir_all(&out).unwrap();
    std::fs::create_dir_all(&elsewhere).unwrap();
    let list = d.path().join("pairs.txt");
    // A folder link: the output's folder would lie outside -o.
    std::os::unix::fs::symlink(&elsewhere, out.join("sub")).unwrap();
    std::fs::write(&list, "a/left.png a/right.png sub/x\n").unwrap();
    let o = infer(&["--list", s(&list), "-o", s(&out), "--format", "pfm"]);
    assert_one_error(&o, &["x.pfm", "outside the output folder"]);
    assert!(files_below(&elsewhere).is_empty());
    // A link at the output's own name is replaced; the file it pointed to is untouched.
    let victim = elsewhere.join("file");
    std::fs::write(&victim, "keep").unwrap();
    std::os::unix::fs::symlink(&victim, out.join("y.pfm")).unwrap();
    std::fs::write(&list, "a/left.png a/right.png y\n").unwrap();
    let o = infer(&["--list", s(&list), "-o", s(&out), "--format", "pfm"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep");
    let meta = std::fs::symlink_metadata(out.join("y.pfm")).unwrap();
    assert!(meta.is_file(), "the link is replaced by the result");
}

#[test]
fn eval_report_through_a_folder_link_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    let (report, elsewhere) = (d.path().join("report"), d.path().join("elsewhere"));
    std::fs::create_dir_all(&report).unwrap();
    std::fs::create_dir_all(&elsewhere).unwrap();
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(&elsewhere, report.join("thumbs")).unwrap();
        let o = eval_kitti(&rootk, &pred, &["--report", s(&report)]);
        assert_one_error(&o, &["outside the output folder"]);
        assert!(files_below(&elsewhere).is_empty());
    }
}

/// True while another process holds an exclusive flock on `path`.
#[cfg(target_os = "linux")]
fn locked(path: &Path) -> bool {
    !Command::new("flock")
        .args(["-n", "-x", s(path), "true"])
        .status()
        .unwrap()
        .success()
}

#[cfg(target_os = "linux")]
#[test]
fn skip_existing_keeps_the_temporary_files_of_a_live_run() {
    let d = tempfile::tempdir().unwrap();
    pair(&d.path().join("a"));
    let out = d.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let list = d.path().join("pairs.txt");
    std::fs::write(&list, "a/left.png a/right.png x\n").unwrap();
    // Another run's temporary file, its lock held as the tool holds it while writing.
    let tmp = out.join(".x.pfm.AbC123.tmp");
    std::fs::write(&tmp, "partial").unwrap();
    // -o: the lock stays with flock itself, not the sleep it starts, so killing flock frees it.
    let mut writer = Command::new("flock")
        .args(["-o", "-x", s(&tmp), "sleep", "60"])
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !locked(&tmp) && t0.elapsed().as_secs() < 20 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let run = || {
        infer(&[
            "--list",
            s(&list),
            "-o",
            s(&out),
            "--format",
            "pfm",
            "--skip-existing",
        ])
    };
    let o = run();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(tmp.exists(), "a live writer's temporary file is kept");
    writer.kill().unwrap();
    writer.wait().unwrap();
    // Its writer gone, the file is stale and the next resume clears it.
    let o = run();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!tmp.exists(), "a dead writer's temporary file is removed");
}

// ---- bounded reads and work ----

/// Runs the tool, killing it (and failing) if it has not ended within `secs`.
fn within(secs: u64, args: &[&str]) -> Output {
    let mut child = bin()
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed().as_secs() >= secs {
            child.kill().unwrap();
            panic!("{args:?} still running after {secs} s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[cfg(unix)]
#[test]
fn special_files_and_endless_inputs_are_refused_promptly() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = pair(d.path());
    let fifo = d.path().join("left.fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let w = weights();
    let out = d.path().join("out");
    let infer_with = |extra: &[&str]| -> Output {
        let mut all = vec![
            "--quiet",
            "infer",
            "--weights",
            &w,
            "--iters",
            "1,1",
            "-o",
            s(&out),
        ];
        all.extend_from_slice(extra);
        within(30, &all)
    };
    let o = infer_with(&[s(&fifo), s(&r)]);
    assert_one_error(&o, &["left.fifo", "not a regular file"]);
    let o = infer_with(&["--noise", "/dev/zero", s(&l), s(&r)]);
    assert_one_error(&o, &["/dev/zero", "not a regular file"]);
    let o = infer_with(&["--list", "/dev/zero"]);
    assert_one_error(&o, &["/dev/zero", "larger than"]);
    let o = within(30, &["--quiet", "eval", "--merge", "/dev/zero"]);
    assert_one_error(&o, &["/dev/zero", "not a regular file"]);
    let ckpt = d.path().join("c.pth");
    std::fs::write(&ckpt, "x").unwrap();
    let converted = d.path().join("c.safetensors");
    let o = within(
        30,
        &[
            "--quiet",
            "convert",
            "--config",
            "stereoflow-s",
            s(&ckpt),
            s(&converted),
            "--map",
            "/dev/zero",
        ],
    );
    assert_one_error(&o, &["/dev/zero", "larger than"]);
    // The weights: a folder or a device is named as such.
    let dir = d.path().to_str().unwrap().to_string();
    let o = within(
        30,
        &[
            "--quiet",
            "infer",
            "--weights",
            &dir,
            s(&l),
            s(&r),
            "-o",
            s(&out),
        ],
    );
    assert_one_error(&o, &["is a folder"]);
    let o = within(
        30,
        &[
            "--quiet",
            "infer",
            "--weights",
            "/dev/zero",
            s(&l),
            s(&r),
            "-o",
            s(&out),
        ],
    );
    assert_one_error(&o, &["/dev/zero", "not a regular file"]);
    assert!(!out.exists(), "nothing written");
}

#[test]
fn work_is_bounded() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = pair(d.path());
    let out = d.path().join("out.pfm");
    let w = weights();
    let o = stereoflow(&[
        "--quiet",
        "infer",
        "--weights",
        &w,
        "--iters",
        "1000000,1",
        s(&l),
        s(&r),
        "-o",
        s(&out),
    ]);
    assert_one_error(&o, &["--iters", "expected 1 to 256"]);
    let o = stereoflow(&[
        "--quiet",
        "infer",
        "--weights",
        &w,
        "--steps",
        "1000000",
        s(&l),
        s(&r),
        "-o",
        s(&out),
    ]);
    assert_one_error(&o, &["--steps", "expected 1 to 256"]);
    // More threads than cores: a warning, and the run takes the cores there are.
    let o = within(
        60,
        &[
            "--threads",
            "100000",
            "infer",
            "--weights",
            &w,
            "--iters",
            "1,1",
            "--steps",
            "1",
            s(&l),
            s(&r),
            "-o",
            s(&out),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("warning: --threads 100000"));
}

#[test]
fn option_mistakes_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = pair(d.path());
    let out = d.path().join("out");
    for (extra, names) in [
        (
            &["--vmin", "5", "--vmax", "1"][..],
            &["--vmin", "--vmax"][..],
        ),
        (&["--z-far", "10"], &["--z-far", "ply"]),
        (
            &["--max-memory", "1e30"],
            &["--max-memory", "beyond any machine"],
        ),
        (&["--scale", "1e-9"], &["left.png", "--scale", "32 pixels"]),
    ] {
        let mut args = extra.to_vec();
        args.extend([s(&l), s(&r), "-o", s(&out)]);
        let o = infer(&args);
        assert_one_error(&o, names);
    }
    assert!(!out.exists());
}

#[test]
fn non_finite_weights_are_refused_naming_the_tensor() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = pair(d.path());
    let mut bytes = std::fs::read(weights()).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let (name, offsets) = header
        .as_object()
        .unwrap()
        .iter()
        .find(|(k, v)| *k != "__metadata__" && v["dtype"] == "F32")
        .map(|(k, v)| (k.clone(), v["data_offsets"].clone()))
        .unwrap();
    let start = 8 + n + offsets[0].as_u64().unwrap() as usize;
    bytes[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let nan = d.path().join("nan.safetensors");
    std::fs::write(&nan, bytes).unwrap();
    let out = d.path().join("out.pfm");
    let o = stereoflow(&[
        "--quiet",
        "infer",
        "--weights",
        s(&nan),
        s(&l),
        s(&r),
        "-o",
        s(&out),
    ]);
    assert_one_error(&o, &["nan.safetensors", &format!("`{name}`"), "non-finite"]);
    assert!(!out.exists());
}

#[test]
fn failed_eval_removes_the_folders_it_made() {
    let d = tempfile::tempdir().unwrap();
    let (rootk, pred) = (d.path().join("k"), d.path().join("p"));
    kitti_one(&rootk, &pred);
    let blocker = d.path().join("file");
    std::fs::write(&blocker, "x").unwrap();
    let json = d.path().join("new/deeper/r.json");
    let csv = blocker.join("r.csv");
    let o = eval_kitti(&rootk, &pred, &["--json", s(&json), "--csv", s(&csv)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(!d.path().join("new").exists(), "no empty folders left");
}
