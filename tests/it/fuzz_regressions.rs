//! The fuzz corpus as regression tests: every file under `fuzz/seeds/<target>/`
//! and `fuzz/regressions/<target>/` (crashes and hangs found by scripts/tools/fuzz.sh,
//! minimised) must be refused or accepted, never crash the tool.
//!
//! Two checks per file:
//! - `corpus_entry_points_return`: the fuzz target's own entry point
//!   (fuzz/src/bin/<target>.rs, repeated in `entry` below) on the file, run in a
//!   child process of this test binary, so that a stack overflow or an allocation
//!   abort (which no `catch_unwind` can stop) fails only that file and is reported
//!   as such; a panic is reported with its message, a run over `TIME_LIMIT` as a hang.
//! - `corpus_cli_exits_cleanly`: the release/debug binary on the file, the way a
//!   user gives it (`info`, `convert`, `eval`, `infer --list`): exit 0 or 1, no
//!   signal, no panic message.
//!
//! The fuzzing itself is not run here (too long): see fuzz/README.md.

use std::io::Read;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use stereoflow::datasets::middlebury::Calib;
use stereoflow::datasets::{DatasetKind, DatasetSpec, Sample};
use stereoflow::evaluation::metrics::Protocol;
use stereoflow::io::DisparityMap;

const TARGETS: [&str; 12] = [
    "image",
    "pfm",
    "exr",
    "npy",
    "kitti_png",
    "safetensors",
    "pth",
    "calib",
    "list",
    "config",
    "mapping",
    "merge_part",
];
const CHILD_ENV: &str = "STEREOFLOW_FUZZ_REGRESSION_CHILD";
const TIME_LIMIT: Duration = Duration::from_secs(120);

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Every (target, file) of the corpus, seeds first.
fn corpus() -> Vec<(&'static str, PathBuf)> {
    let mut files = Vec::new();
    for kind in ["seeds", "regressions"] {
        for t in TARGETS {
            let dir = repo().join("fuzz").join(kind).join(t);
            let Ok(rd) = std::fs::read_dir(&dir) else {
                continue;
            };
            let mut here: Vec<PathBuf> = rd
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect();
            here.sort();
            files.extend(here.into_iter().map(|p| (t, p)));
        }
    }
    files
}

/// The file name a target's input gets (the fuzz targets' fixed names).
fn input_name(target: &str) -> &'static str {
    match target {
        "image" | "kitti_png" => "input.png",
        "pfm" => "input.pfm",
        "exr" => "input.exr",
        "npy" => "input.npy",
        "safetensors" => "input.safetensors",
        "pth" => "input.pth",
        "calib" => "calib.txt",
        "list" => "pairs.txt",
        "config" => "config.json",
        "mapping" => "mapping.toml",
        "merge_part" => "part.json",
        _ => unreachable!("unknown target {target}"),
    }
}

/// A 4x4 Middlebury sample (views, ground truth) in `dir`, its calib.txt at `dir/calib.txt`
/// (the calib target's fixture).
fn calib_sample(dir: &Path) -> Sample {
    let view = image::RgbImage::from_fn(4, 4, |x, y| {
        image::Rgb([(x * 60) as u8, (y * 60) as u8, 128])
    });
    view.save(dir.join("im0.png")).unwrap();
    view.save(dir.join("im1.png")).unwrap();
    let gt = DisparityMap::new(4, 4, (0..16).map(|i| i as f32).collect());
    stereoflow::io::pfm::write_pfm(&dir.join("disp0GT.pfm"), &gt).unwrap();
    Sample {
        id: "fuzz".into(),
        left: dir.join("im0.png"),
        right: dir.join("im1.png"),
        gt: Some(dir.join("disp0GT.pfm")),
        calib: Some(dir.join("calib.txt")),
        ..Default::default()
    }
}

/// The entry point of fuzz target `target` on `data` (same calls as fuzz/src/bin/<target>.rs).
fn entry(target: &str, data: &[u8], dir: &Path) {
    let spec = DatasetSpec::default();
    let input = || {
        let p = dir.join(input_name(target));
        std::fs::write(&p, data).unwrap();
        p
    };
    match target {
        "image" => {
            let p = input();
            let _ = stereoflow::io::image_file::image_size(&p);
            let _ = stereoflow::io::read_rgb(&p);
        }
        "pfm" | "exr" | "npy" => {
            let _ = stereoflow::io::read_disparity(&input());
        }
        "kitti_png" => {
            let p = input();
            let _ = stereoflow::io::read_disparity(&p);
            let _ = stereoflow::info::describe(&p, None, &spec);
        }
        "safetensors" => {
            if let Ok(h) = stereoflow::weights::manifest::safetensors_header_of_buffer(
                data,
                "input.safetensors",
            ) {
                let _ = stereoflow::weights::manifest::check_weights_header(h, "input.safetensors");
            }
            let p = input();
            let _ = stereoflow::weights::manifest::check_weights_file(&p);
            let _ = stereoflow::info::describe(&p, None, &spec);
            let _ = stereoflow::weights::convert::read_checkpoint(&p);
        }
        "pth" => {
            let _ = stereoflow::weights::convert::read_checkpoint(&input());
        }
        "calib" => {
            let sample = calib_sample(dir);
            let p = input();
            if let Ok(c) = Calib::read(&p) {
                let _ = c.ndisp();
                for k in c.values.keys() {
                    let _ = c.number(k);
                }
            }
            let pred = DisparityMap::new(4, 4, (0..16).map(|i| i as f32 * 0.9 - 1.0).collect());
            let protocol = Protocol::new(
                DatasetKind::Middlebury,
                stereoflow::evaluation::metrics::ProtocolName::Official,
                1,
            )
            .unwrap();
            let _ = stereoflow::eval::score_sample(
                &sample,
                pred.clone(),
                &dir.join("pred.pfm"),
                &protocol,
                true,
                vec![stereoflow::eval::Ranking {
                    kind: stereoflow::eval::RankingKind::Spread,
                    map: pred,
                    path: dir.join("pred.std.pfm"),
                }],
            );
        }
        "list" => {
            let _ = stereoflow::datasets::pairs::pairs_from_list(&input());
        }
        "merge_part" => {
            let part = input();
            let _ = stereoflow::evaluation::merge::merge(std::slice::from_ref(&part));
            let _ = stereoflow::evaluation::merge::merge(&[part.clone(), part]);
        }
        "config" => {
            let text = String::from_utf8_lossy(data);
            if let Ok(cfg) = stereoflow::engine::config::Config::from_json(&text) {
                if cfg.validate().is_ok() {
                    let _ = cfg.stage1_settings().clip();
                    let _ = cfg.stage2_settings().clip();
                    let _ = cfg.stage1_level_offset();
                    let _ = cfg.stage1_candidates();
                }
            }
            let _ = stereoflow::weights::manifest::Spec::from_config_json(&text);
        }
        "mapping" => {
            if let Ok(m) = stereoflow::weights::convert::Mapping::read(&input()) {
                for name in [
                    "module.fnet.conv1.weight",
                    "",
                    "a*b",
                    "stage1.gru.0.convz.bias",
                ] {
                    let _ = m.apply(name);
                }
                for p in m.drop.iter().chain(m.exact.keys()).chain(m.prefix.keys()) {
                    let _ = m.apply(p);
                }
            }
        }
        _ => unreachable!("unknown target {target}"),
    }
}

/// Runs `cmd` to the end or `TIME_LIMIT`; Err describes a crash, a hang or a panic.
fn run_checked(mut cmd: Command, ok_codes: &[i32]) -> Result<(), String> {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Drain the pipes while waiting, so a chatty child never blocks on a full pipe.
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let t_out = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = out.read_to_end(&mut s);
        s
    });
    let t_err = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = err.read_to_end(&mut s);
        s
    });
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if start.elapsed() > TIME_LIMIT {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let text = String::from_utf8_lossy(&t_out.join().unwrap()).into_owned()
        + &String::from_utf8_lossy(&t_err.join().unwrap());
    let panic_line = text.lines().find(|l| l.contains("panicked at")).map(|l| {
        // The message is the line after "panicked at FILE:LINE:COL:".
        let rest: Vec<&str> = text.lines().skip_while(|x| *x != l).take(2).collect();
        rest.join(" ")
    });
    let tail = || {
        text.lines()
            .filter(|l| !l.trim().is_empty())
            .rev()
            .take(3)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join(" | ")
    };
    match status {
        None => Err(format!(
            "hang: still running after {}s",
            TIME_LIMIT.as_secs()
        )),
        Some(s) if s.signal().is_some() => {
            let sig = s.signal().unwrap();
            let what = match sig {
                6 => "SIGABRT (allocation failure, stack overflow or abort)",
                11 => "SIGSEGV (stack overflow?)",
                9 => "SIGKILL (out of memory?)",
                _ => "signal",
            };
            Err(format!("killed by signal {sig}, {what}: {}", tail()))
        }
        Some(_) if panic_line.is_some() => Err(format!("panic: {}", panic_line.unwrap())),
        Some(s) if !ok_codes.contains(&s.code().unwrap_or(-1)) => {
            Err(format!("exit status {:?}: {}", s.code(), tail()))
        }
        Some(_) => Ok(()),
    }
}

fn report(what: &str, failures: &[String], total: usize) {
    assert!(
        failures.is_empty(),
        "{} of {total} corpus file(s) crash {what}:\n  {}",
        failures.len(),
        failures.join("\n  ")
    );
}

/// Child side of `corpus_entry_points_return`: does nothing unless the parent set `CHILD_ENV`.
#[test]
fn corpus_entry_child() {
    let Ok(job) = std::env::var(CHILD_ENV) else {
        return;
    };
    let (target, file) = job.split_once('\t').unwrap();
    let data = std::fs::read(file).unwrap();
    let dir = tempfile::tempdir().unwrap();
    entry(target, &data, dir.path());
}

#[test]
fn corpus_entry_points_return() {
    let files = corpus();
    assert!(
        files.len() >= TARGETS.len(),
        "fuzz/seeds/ is missing or nearly empty ({} files)",
        files.len()
    );
    for t in TARGETS {
        assert!(
            files.iter().any(|(tt, _)| *tt == t),
            "no corpus file for target {t} in fuzz/seeds/{t}"
        );
    }
    let exe = std::env::current_exe().unwrap();
    let mut failures = Vec::new();
    for (t, f) in &files {
        let mut cmd = Command::new(&exe);
        cmd.args([
            "corpus_entry_child",
            "--exact",
            "--nocapture",
            "--test-threads",
            "1",
        ]);
        cmd.env(CHILD_ENV, format!("{t}\t{}", f.display()));
        // libtest exits 0 when the child test returns, 101 when it panicked.
        if let Err(e) = run_checked(cmd, &[0]) {
            failures.push(format!(
                "{} [{t} entry point]: {e}",
                f.strip_prefix(repo()).unwrap_or(f).display()
            ));
        }
    }
    report("the fuzz targets' entry points", &failures, files.len());
}

fn stereoflow() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_stereoflow"));
    c.arg("--quiet").arg("--threads").arg("1");
    c
}

/// `file` copied into `dir` under a name with the extension the target's files have.
fn staged(target: &str, file: &Path, dir: &Path) -> PathBuf {
    let want = Path::new(input_name(target))
        .extension()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    let name = file
        .file_name()
        .unwrap()
        .to_string_lossy()
        .replace(':', "_");
    let has = Path::new(&name)
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    let ok = match target {
        "image" => matches!(has.as_deref(), Some("png" | "jpg" | "jpeg")),
        _ => has.as_deref() == Some(want.as_str()),
    };
    let p = dir.join(if ok { name } else { format!("{name}.{want}") });
    std::fs::copy(file, &p).unwrap();
    p
}

/// The commands a user would run on a file of `target` (each must exit 0 or 1).
fn cli_commands(target: &str, file: &Path, dir: &Path) -> Vec<Command> {
    let out = dir.join("out");
    let converted = dir.join("converted.safetensors");
    let mut cmds = Vec::new();
    match target {
        "image" | "pfm" | "exr" | "npy" | "kitti_png" => {
            let mut c = stereoflow();
            c.arg("info").arg(staged(target, file, dir));
            cmds.push(c);
        }
        "safetensors" => {
            let p = staged(target, file, dir);
            let mut c = stereoflow();
            c.arg("info").arg(&p);
            cmds.push(c);
            let mut c = stereoflow();
            c.arg("convert")
                .arg(&p)
                .arg(&converted)
                .args(["--config", "stereoflow-tiny"]);
            cmds.push(c);
        }
        "pth" => {
            let mut c = stereoflow();
            c.arg("convert")
                .arg(staged(target, file, dir))
                .arg(&converted)
                .args(["--config", "stereoflow-tiny"]);
            cmds.push(c);
        }
        "calib" => {
            // A one-scene MiddEval3 layout whose calib.txt is the file, and a prediction for it.
            let root = dir.join("MiddEval3");
            let scene = root.join("trainingQ").join("Fuzz");
            std::fs::create_dir_all(&scene).unwrap();
            calib_sample(&scene);
            image::GrayImage::from_pixel(4, 4, image::Luma([255]))
                .save(scene.join("mask0nocc.png"))
                .unwrap();
            std::fs::copy(file, scene.join("calib.txt")).unwrap();
            let pred = dir.join("pred");
            let p = pred.join("trainingQ").join("Fuzz");
            std::fs::create_dir_all(&p).unwrap();
            let map = DisparityMap::new(4, 4, (0..16).map(|i| i as f32 * 0.9 - 1.0).collect());
            stereoflow::io::pfm::write_pfm(&p.join("im0.pfm"), &map).unwrap();
            let mut c = stereoflow();
            c.args(["eval", "--dataset", "middlebury", "--root"])
                .arg(&root)
                .arg("--pred-dir")
                .arg(&pred);
            cmds.push(c);
        }
        "merge_part" => {
            let mut c = stereoflow();
            c.arg("eval")
                .arg("--merge")
                .arg(staged(target, file, dir))
                .arg("--json")
                .arg(out.join("merged.json"));
            cmds.push(c);
        }
        "list" => {
            let mut c = stereoflow();
            c.arg("infer")
                .arg("--list")
                .arg(staged(target, file, dir))
                .arg("-o")
                .arg(&out);
            cmds.push(c);
        }
        "config" => {
            // A converted-weights file without tensors whose stored config is the file.
            let cfg = String::from_utf8_lossy(&std::fs::read(file).unwrap()).into_owned();
            let header = serde_json::json!({ "__metadata__": { "config": cfg } }).to_string();
            let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
            bytes.extend_from_slice(header.as_bytes());
            let w = dir.join("config-only.safetensors");
            std::fs::write(&w, bytes).unwrap();
            let mut c = stereoflow();
            c.arg("info").arg(&w);
            cmds.push(c);
            let views = repo().join("tests/data/motorcycle");
            let mut c = stereoflow();
            c.arg("infer")
                .arg(views.join("im0.png"))
                .arg(views.join("im1.png"))
                .arg("--weights")
                .arg(&w)
                .arg("-o")
                .arg(&out);
            cmds.push(c);
        }
        "mapping" => {
            let mut c = stereoflow();
            c.arg("convert")
                .arg(repo().join("tests/fixtures/convert/tiny.pth"))
                .arg(&converted)
                .args(["--config", "stereoflow-tiny", "--map"])
                .arg(staged(target, file, dir));
            cmds.push(c);
        }
        _ => unreachable!("unknown target {target}"),
    }
    cmds
}

#[test]
fn corpus_cli_exits_cleanly() {
    let files = corpus();
    let mut failures = Vec::new();
    for (t, f) in &files {
        let dir = tempfile::tempdir().unwrap();
        for cmd in cli_commands(t, f, dir.path()) {
            let line = format!(
                "stereoflow {}",
                cmd.get_args()
                    .skip(3)
                    .map(|a| Path::new(a)
                        .file_name()
                        .map_or(a, |n| n)
                        .to_string_lossy()
                        .into_owned())
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            if let Err(e) = run_checked(cmd, &[0, 1]) {
                failures.push(format!(
                    "{} [{line}]: {e}",
                    f.strip_prefix(repo()).unwrap_or(f).display()
                ));
            }
        }
    }
    report("the command line", &failures, files.len());
}
