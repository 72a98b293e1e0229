//! One test per dataset layout, built in a temporary folder from tiny
//! synthetic files, scored end to end with answers worked out by hand.

use crate::common::*;
use std::path::Path;
use stereoflow::datasets::{self, DatasetKind, DatasetSpec};
use stereoflow::eval::{self, EvalJob};
use stereoflow::evaluation::metrics::{Protocol, ProtocolName, Region};
use stereoflow::io::DisparityMap;
use stereoflow::numpy_rng;

fn job(kind: DatasetKind, root: &Path, pred: &Path, protocol: &str) -> EvalJob {
    EvalJob {
        kind,
        spec: DatasetSpec {
            root: root.to_path_buf(),
            ..Default::default()
        },
        protocol: ProtocolName::parse(protocol).unwrap(),
        thresholds: None,
        pred_dir: pred.to_path_buf(),
        model: None,
        save_dir: None,
        skip_missing: false,
        shard: None,
        result_files: Vec::new(),
        error_maps: None,
        report_dir: None,
        progress: false,
    }
}

fn summary(r: &stereoflow::evaluation::scores::Report, region: Region) -> &[(String, f64)] {
    r.summary
        .iter()
        .find(|(g, _)| *g == region)
        .unwrap()
        .1
        .as_ref()
        .unwrap()
}

/// KITTI 2015, 6x2, two identical frames. gt 50 everywhere except (0,0)
/// (stored 0 = invalid); noc also lacks (5,1). Foreground is x >= 3.
/// The prediction is exact except (2,0) = 60 (a D1 outlier) and (4,1) left
/// empty (0), which background interpolation fills with 50.
fn make_kitti2015(root: &Path, pred: &Path) {
    let t = root.join("training");
    let gt = map_from_fn(6, 2, |x, y| {
        if (x, y) == (0, 0) {
            f32::INFINITY
        } else {
            50.0
        }
    });
    let mut noc = gt.clone();
    noc.set(5, 1, f32::INFINITY);
    let mut p = map_from_fn(6, 2, |_, _| 50.0);
    p.set(2, 0, 60.0);
    p.set(4, 1, f32::INFINITY);
    for name in ["000000_10.png", "000001_10.png"] {
        write_rgb(&t.join("image_2").join(name), 6, 2);
        write_rgb(&t.join("image_3").join(name), 6, 2);
        write_kitti(&t.join("disp_occ_0").join(name), &gt);
        write_kitti(&t.join("disp_noc_0").join(name), &noc);
        write_gray8(&t.join("obj_map").join(name), 6, 2, |x, _| {
            if x >= 3 {
                1
            } else {
                0
            }
        });
        write_kitti(&pred.join("training/image_2").join(name), &p);
    }
    // The _11 frames have no ground truth and must not be listed.
    write_rgb(&t.join("image_2/000000_11.png"), 6, 2);
}

#[test]
fn kitti2015_official_devkit_figures() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("kitti"), d.path().join("pred"));
    make_kitti2015(&root, &pred);
    let r = eval::run(&job(DatasetKind::Kitti2015, &root, &pred, "official")).unwrap();
    assert_eq!(r.images.len(), 2);
    assert_eq!(r.images[0].id, "training/image_2/000000_10");
    let all = summary(&r, Region::All);
    assert_close(metric(all, "d1"), 100.0 / 11.0, 1e-9, "D1-all");
    assert_close(metric(all, "d1_bg"), 20.0, 1e-9, "D1-bg: 1 of 5");
    assert_close(metric(all, "d1_fg"), 0.0, 1e-9, "D1-fg");
    assert_close(
        metric(all, "density"),
        100.0 * 10.0 / 11.0,
        1e-9,
        "density over gt pixels",
    );
    assert_close(
        metric(all, "d1_est"),
        10.0,
        1e-9,
        "D1 over originally valid pixels",
    );
    assert_close(
        metric(all, "epe"),
        10.0 / 11.0,
        1e-6,
        "EPE after interpolation",
    );
    let noc = summary(&r, Region::Noc);
    assert_close(metric(noc, "d1"), 10.0, 1e-9, "D1-noc");
}

#[test]
fn kitti2015_paper_protocols() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("kitti"), d.path().join("pred"));
    make_kitti2015(&root, &pred);
    let r = eval::run(&job(DatasetKind::Kitti2015, &root, &pred, "raft")).unwrap();
    let all = summary(&r, Region::All);
    // No interpolation: the empty pixel is invalid, counted in totbad.
    assert_close(
        metric(all, "d1"),
        100.0 / 11.0,
        1e-9,
        "d1 (>3 px, valid only)",
    );
    assert_close(metric(all, "invalid"), 100.0 / 11.0, 1e-9, "invalid");
    assert_close(metric(all, "totbad_3.0"), 200.0 / 11.0, 1e-9, "totbad");
    assert_close(metric(all, "epe"), 1.0, 1e-6, "EPE over the valid pixels");
}

/// One KITTI 2012 training frame `name` under `root` (both views, `gt` as disp_occ and
/// disp_noc) and its prediction `p` under `pred`.
fn write_kitti2012_frame(
    root: &Path,
    pred: &Path,
    name: &str,
    gt: &DisparityMap,
    p: &DisparityMap,
) {
    write_kitti_views_and_gt(
        root,
        ["colored_0", "colored_1", "disp_occ", "disp_noc"],
        name,
        gt,
    );
    write_kitti(&pred.join("training/colored_0").join(name), p);
}

#[test]
fn kitti2012_layout() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k12"), d.path().join("pred"));
    let gt = map_from_fn(5, 2, |_, _| 20.0);
    let p = map_from_fn(5, 2, |x, _| if x == 0 { 22.5 } else { 20.0 });
    for name in ["000000_10.png", "000001_10.png", "000002_10.png"] {
        write_kitti2012_frame(&root, &pred, name, &gt, &p);
    }
    let r = eval::run(&job(DatasetKind::Kitti2012, &root, &pred, "official")).unwrap();
    assert_eq!(r.images.len(), 3);
    let noc = summary(&r, Region::Noc);
    assert_close(metric(noc, "bad_2.0"), 20.0, 1e-9, "Out-Noc 2px");
    assert_close(metric(noc, "bad_3.0"), 0.0, 1e-9, "Out-Noc 3px");
    assert_close(metric(noc, "epe"), 0.5, 1e-6, "Avg-Noc");
}

/// MiddEval3/trainingH/Scene, 8x4, gt 4 except (7,0) = inf; mask rows 0
/// and 3 are 255, row 1 is 128, row 2 is 0. The prediction is at Q (4x2):
/// 2.0 (exact after x2) except [0][0] = 2.5 (error 1 over a 2x2 block),
/// [1][0] = 100 (x2 = 200, clamped to ndisp 10: error 6) and [1][3] = inf.
fn make_middlebury(root: &Path, pred: &Path, scene: &str) {
    let s = root.join("trainingH").join(scene);
    write_rgb(&s.join("im0.png"), 8, 4);
    write_rgb(&s.join("im1.png"), 8, 4);
    write_pfm(
        &s.join("disp0GT.pfm"),
        &map_from_fn(
            8,
            4,
            |x, y| if (x, y) == (7, 0) { f32::INFINITY } else { 4.0 },
        ),
    );
    write_gray8(&s.join("mask0nocc.png"), 8, 4, |_, y| {
        [255, 128, 0, 255][y as usize]
    });
    std::fs::write(s.join("calib.txt"), "cam0=[1 0 0; 0 1 0; 0 0 1]\ndoffs = 0\nbaseline=100\nwidth=8\nheight=4\nndisp = 10\nisint=0\n").unwrap();
    let mut q = map_from_fn(4, 2, |_, _| 2.0);
    q.set(0, 0, 2.5);
    q.set(0, 1, 100.0);
    q.set(3, 1, f32::INFINITY);
    write_pfm(&pred.join("trainingH").join(scene).join("im0.pfm"), &q);
}

#[test]
fn middlebury_sdk_semantics() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("MiddEval3"), d.path().join("pred"));
    make_middlebury(&root, &pred, "Toy");
    let r = eval::run(&job(DatasetKind::Middlebury, &root, &pred, "official")).unwrap();
    assert_eq!(r.images[0].id, "trainingH/Toy/im0");
    // At H the official 2.0 threshold is compared at 1.0 and 1.0 at 0.5.
    let all = summary(&r, Region::All);
    assert_close(
        metric(all, "bad_2.0"),
        100.0 * 4.0 / 31.0,
        1e-9,
        "bad 2.0 all",
    );
    assert_close(
        metric(all, "bad_1.0"),
        100.0 * 8.0 / 31.0,
        1e-9,
        "bad 1.0 all",
    );
    assert_close(
        metric(all, "invalid"),
        100.0 * 4.0 / 31.0,
        1e-9,
        "invalid all",
    );
    assert_close(
        metric(all, "totbad_2.0"),
        100.0 * 8.0 / 31.0,
        1e-9,
        "totbad all",
    );
    assert_close(metric(all, "epe"), 28.0 / 27.0, 1e-6, "avgErr over valid");
    let noc = summary(&r, Region::Noc);
    assert_close(
        metric(noc, "bad_2.0"),
        100.0 * 2.0 / 15.0,
        1e-9,
        "bad 2.0 noc (only mask 255)",
    );
    assert_close(
        metric(noc, "invalid"),
        100.0 * 2.0 / 15.0,
        1e-9,
        "invalid noc",
    );
    assert_close(metric(noc, "epe"), 14.0 / 13.0, 1e-6, "avgErr noc");
    // The split is found by itself when only one is present, or given.
    let mut j = job(DatasetKind::Middlebury, &root, &pred, "igev");
    j.spec.split = Some("H".into());
    // Papers' scripts run at the split's own resolution: a Q prediction is refused.
    let e = format!("{:#}", eval::run(&j).unwrap_err());
    assert!(e.contains("im0.pfm") && e.contains("does not match"), "{e}");
    // At H: 2 px in H pixels, no clamping; invalid pixels counted in totbad.
    let q = stereoflow::io::read_disparity(&pred.join("trainingH/Toy/im0.pfm")).unwrap();
    write_pfm(
        &pred.join("trainingH/Toy/im0.pfm"),
        &stereoflow::evaluation::metrics::middlebury::upsample_nearest(&q, 2),
    );
    let r = eval::run(&j).unwrap();
    let noc = summary(&r, Region::Noc);
    assert_close(
        metric(noc, "bad_2.0"),
        100.0 * 2.0 / 15.0,
        1e-9,
        "igev bad 2.0 noc",
    );
    assert_close(
        metric(noc, "totbad_2.0"),
        100.0 * 4.0 / 15.0,
        1e-9,
        "igev totbad 2.0 noc",
    );
    assert_close(
        metric(noc, "epe"),
        (2.0 + 2.0 * 196.0) / 13.0,
        1e-5,
        "igev epe (no clamp)",
    );
}

/// The KITTI 2012 devkit scores a frame whose prediction is entirely invalid as 0
/// in its `*_est` figures and still averages over every frame.
#[test]
fn kitti2012_official_empty_frame_scores_zero_est() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k12"), d.path().join("pred"));
    let gt = map_from_fn(5, 2, |_, _| 20.0);
    let good = map_from_fn(5, 2, |x, _| if x == 0 { 22.5 } else { 20.0 });
    let empty = map_from_fn(5, 2, |_, _| f32::INFINITY); // stored as 0: no prediction
    for (name, p) in [
        ("000000_10.png", &empty),
        ("000001_10.png", &good),
        ("000002_10.png", &good),
    ] {
        write_kitti2012_frame(&root, &pred, name, &gt, p);
    }
    let r = eval::run(&job(DatasetKind::Kitti2012, &root, &pred, "official")).unwrap();
    let noc = summary(&r, Region::Noc);
    // Frames 1 and 2: 2 of 10 pixels off by 2.5 px; frame 0 scores 0 (not left out).
    assert_close(
        metric(noc, "bad_2.0_est"),
        (0.0 + 20.0 + 20.0) / 3.0,
        1e-9,
        "Out-Noc 2px est",
    );
    assert_close(
        metric(noc, "epe_est"),
        (0.0 + 0.5 + 0.5) / 3.0,
        1e-6,
        "Avg-Noc est",
    );
    assert_close(metric(noc, "density"), 200.0 / 3.0, 1e-9, "density");
    let frame0 = r.images[0]
        .regions
        .iter()
        .find(|g| g.region == Region::Noc)
        .unwrap()
        .metrics
        .as_ref()
        .unwrap();
    assert_eq!(metric(frame0, "bad_3.0_est"), 0.0);
    // KITTI 2015's devkit pools pixels: an empty frame adds nothing there.
    let p = Protocol::new(DatasetKind::Kitti2015, ProtocolName::Official, 1).unwrap();
    assert!(!p.empty_est_scores_zero);
}

/// MiddEval3 trainingQ scene 4x1 with gt 2 and an all-255 mask; `isint` as given.
fn make_integer_scene(root: &Path, pred: &Path, isint: u8) {
    let s = root.join("trainingQ").join("Int");
    write_rgb(&s.join("im0.png"), 4, 1);
    write_rgb(&s.join("im1.png"), 4, 1);
    write_pfm(&s.join("disp0GT.pfm"), &map_from_fn(4, 1, |_, _| 2.0));
    write_gray8(&s.join("mask0nocc.png"), 4, 1, |_, _| 255);
    std::fs::write(s.join("calib.txt"), format!("ndisp=10\nisint={isint}\n")).unwrap();
    write_pfm(
        &pred.join("trainingQ/Int/im0.pfm"),
        &DisparityMap::new(4, 1, vec![2.4, 2.5, 2.2, 3.6]),
    );
}

/// The SDK's runeval passes isint as rounddisp: predictions are rounded (half away
/// from zero, after clamping) before scoring, under the official protocol only.
#[test]
fn middlebury_isint_rounds_predictions() {
    for (isint, epe, bad) in [(1, 0.75, 50.0), (0, 2.7 / 4.0, 25.0)] {
        let d = tempfile::tempdir().unwrap();
        let (root, pred) = (d.path().join("MiddEval3"), d.path().join("pred"));
        make_integer_scene(&root, &pred, isint);
        let r = eval::run(&job(DatasetKind::Middlebury, &root, &pred, "official")).unwrap();
        // The printed table says how its thresholds compare at Q.
        let table = stereoflow::evaluation::report::table::to_table(&r);
        assert!(
            table.contains("bad_T counts errors above T/4 px"),
            "{table}"
        );
        let all = summary(&r, Region::All);
        // Rounded: 2, 3, 2, 4 (errors 0, 1, 0, 2). At Q the 2 px threshold compares at 0.5.
        assert_close(metric(all, "epe"), epe, 1e-6, &format!("epe isint={isint}"));
        assert_close(
            metric(all, "bad_2.0"),
            bad,
            1e-9,
            &format!("bad 2.0 isint={isint}"),
        );
        // A paper's script never rounds.
        let r = eval::run(&job(DatasetKind::Middlebury, &root, &pred, "raft")).unwrap();
        assert_close(
            metric(summary(&r, Region::All), "epe"),
            2.7 / 4.0,
            1e-6,
            "raft epe",
        );
    }
}

#[test]
fn middlebury_calib_parser_is_tolerant() {
    use stereoflow::datasets::middlebury::Calib;
    let c =
        Calib::parse("cam0=[1 0 2; 0 1 3; 0 0 1]\n\nndisp=  290\nvmin = 12.5\n# note\nisint=0\r\n")
            .unwrap();
    assert_eq!(c.ndisp().unwrap(), 290.0);
    assert_eq!(c.number("vmin").unwrap(), Some(12.5));
    assert!(Calib::parse("ndisp 290\n").is_err());
    assert!(Calib::parse("width=8\n").unwrap().ndisp().is_err());
}

#[test]
fn eth3d_not_estimated_pixels() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("eth3d"), d.path().join("pred"));
    let scene = "delivery_area_1l";
    let img = root.join("two_view_training").join(scene);
    let gtd = root.join("two_view_training_gt").join(scene);
    write_rgb(&img.join("im0.png"), 4, 1);
    write_rgb(&img.join("im1.png"), 4, 1);
    write_pfm(&gtd.join("disp0GT.pfm"), &map_from_fn(4, 1, |_, _| 2.0));
    write_gray8(&gtd.join("mask0nocc.png"), 4, 1, |x, _| {
        if x < 2 {
            255
        } else {
            128
        }
    });
    // 2.0 exact, 3.0 (err 1), 5.0 > width 4 (not estimated), NaN (not estimated).
    write_pfm(
        &pred.join("two_view_training").join(scene).join("im0.pfm"),
        &DisparityMap::new(4, 1, vec![2.0, 3.0, 5.0, f32::NAN]),
    );
    let r = eval::run(&job(DatasetKind::Eth3d, &root, &pred, "official")).unwrap();
    let all = summary(&r, Region::All);
    assert_close(metric(all, "coverage"), 50.0, 1e-9, "coverage");
    assert_close(metric(all, "bad_0.5"), 50.0, 1e-9, "bad 0.5 over estimated");
    assert_close(metric(all, "bad_1.0"), 0.0, 1e-9, "bad 1.0 is strict");
    assert_close(metric(all, "epe"), 0.5, 1e-9, "avgerr");
    assert_close(metric(all, "a50"), 1.0, 1e-9, "A50 = sorted[floor(2*0.5)]");
    let noc = summary(&r, Region::Noc);
    assert_close(metric(noc, "coverage"), 100.0, 1e-9, "noc coverage");
}

#[test]
fn sceneflow_layout_and_subset() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("sf"), d.path().join("pred"));
    let mut n = 0;
    for letter in ["A", "B"] {
        for seq in ["0000", "0001"] {
            for frame in ["0006.png", "0007.png"] {
                let base = format!("TEST/{letter}/{seq}");
                write_rgb(
                    &root
                        .join("frames_finalpass")
                        .join(&base)
                        .join("left")
                        .join(frame),
                    3,
                    2,
                );
                write_rgb(
                    &root
                        .join("frames_finalpass")
                        .join(&base)
                        .join("right")
                        .join(frame),
                    3,
                    2,
                );
                let gt = map_from_fn(3, 2, |x, _| if n == 0 { 300.0 } else { x as f32 + 1.0 });
                let pfm = Path::new(frame).with_extension("pfm");
                write_pfm(
                    &root.join("disparity").join(&base).join("left").join(&pfm),
                    &gt,
                );
                write_pfm(
                    &pred
                        .join("frames_finalpass")
                        .join(&base)
                        .join("left")
                        .join(&pfm),
                    &gt,
                );
                n += 1;
            }
        }
    }
    let listing = datasets::list(
        DatasetKind::SceneFlow,
        &DatasetSpec {
            root: root.clone(),
            subset: Some(ProtocolName::Igev.sceneflow_subset().into()),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(listing.samples.len(), 8);
    assert_eq!(
        listing.samples[0].id,
        "frames_finalpass/TEST/A/0000/left/0006"
    );
    assert!(listing.samples[0]
        .gt
        .as_ref()
        .unwrap()
        .ends_with("disparity/TEST/A/0000/left/0006.pfm"));
    assert!(listing.samples[0]
        .right
        .ends_with("frames_finalpass/TEST/A/0000/right/0006.png"));
    // The papers' filter removes the first image entirely (gt 300 >= 192):
    // it is reported, not averaged as NaN.
    let r = eval::run(&job(DatasetKind::SceneFlow, &root, &pred, "raft")).unwrap();
    assert_eq!(
        r.without_ground_truth(),
        vec!["frames_finalpass/TEST/A/0000/left/0006"]
    );
    assert_close(metric(summary(&r, Region::All), "epe"), 0.0, 1e-12, "epe");
    let mut j = job(DatasetKind::SceneFlow, &root, &pred, "raft");
    j.spec.subset = Some("bogus".into());
    assert!(eval::run(&j).is_err());
}

#[test]
fn numpy_subset_matches_numpy() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/numpy_subset_seed1000.json"),
    )
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut rng = numpy_rng::Mt19937::new(1000);
    let raw: Vec<u64> = v["raw_uint32_seed1000"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    let ours: Vec<u64> = (0..raw.len()).map(|_| rng.next_u32() as u64).collect();
    assert_eq!(ours, raw, "MT19937 stream after seed(1000)");
    for case in v["cases"].as_array().unwrap() {
        let n = case["n"].as_u64().unwrap() as usize;
        let k = case["k"].as_u64().unwrap() as usize;
        let head: Vec<usize> = case["permutation_head"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        let perm = numpy_rng::Mt19937::new(1000).permutation(n);
        assert_eq!(&perm[..head.len()], &head[..], "permutation({n}) head");
        let subset: Vec<usize> = case["subset_sorted"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(
            numpy_rng::subset_indices(n, k, 1000),
            subset,
            "subset of {k} from {n}"
        );
    }
}

#[test]
fn seeded_normals_match_numpy() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/numpy_subset_seed1000.json"),
    )
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (seed, bits) in v["standard_normal_f32_bits"].as_object().unwrap() {
        let want: Vec<u32> = bits
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_u64().unwrap() as u32)
            .collect();
        let got: Vec<u32> = numpy_rng::Mt19937::new(seed.parse().unwrap())
            .standard_normal_f32(want.len())
            .iter()
            .map(|f| f.to_bits())
            .collect();
        assert_eq!(got, want, "RandomState({seed}).standard_normal as float32");
    }
}

#[test]
fn folder_layout_by_globs() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("mine");
    let pred = d.path().join("pred");
    for s in ["a", "b"] {
        write_rgb(&root.join(s).join("left.png"), 4, 2);
        write_rgb(&root.join(s).join("right.png"), 4, 2);
        write_pfm(
            &root.join(s).join("disp.pfm"),
            &map_from_fn(4, 2, |_, _| 10.0),
        );
        write_pfm(
            &pred.join(s).join("left.pfm"),
            &map_from_fn(4, 2, |x, _| 10.0 + x as f32),
        );
    }
    let g = |p: &str| Some(format!("{}/{p}", root.display()));
    let mut j = job(DatasetKind::Folder, &root, &pred, "official");
    j.spec.left = g("*/left.png");
    j.spec.right = g("*/right.png");
    j.spec.gt = g("*/disp.pfm");
    let r = eval::run(&j).unwrap();
    assert_eq!(
        r.images.iter().map(|i| i.id.as_str()).collect::<Vec<_>>(),
        vec!["a/left", "b/left"]
    );
    let all = summary(&r, Region::All);
    assert_close(metric(all, "epe"), 1.5, 1e-9, "epe");
    assert_close(metric(all, "bad_1.0"), 50.0, 1e-9, "bad 1");
    assert_close(metric(all, "rmse"), (3.5f64).sqrt(), 1e-6, "rmse");
    // Without --root, ids are relative to the pattern's literal folder.
    j.spec.root = Default::default();
    assert_eq!(eval::run(&j).unwrap().images[0].id, "a/left");
    // Mismatched counts are refused.
    j.spec.right = g("a/right.png");
    assert!(format!("{:#}", eval::run(&j).unwrap_err()).contains("paired"));
}

#[test]
fn sharding_partitions_the_samples() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("kitti"), d.path().join("pred"));
    make_kitti2015(&root, &pred);
    let mut ids = Vec::new();
    for k in 0..2 {
        let mut j = job(DatasetKind::Kitti2015, &root, &pred, "official");
        j.shard = Some((k, 2));
        ids.extend(eval::run(&j).unwrap().images.into_iter().map(|i| i.id));
    }
    assert_eq!(
        ids,
        vec!["training/image_2/000000_10", "training/image_2/000001_10"]
    );
}
