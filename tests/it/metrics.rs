//! Hand-built cases with known answers for every edge case in metrics.md.

use crate::common::*;
use stereoflow::datasets::DatasetKind;
use stereoflow::evaluation::metrics::{
    self, kitti, middlebury, quantile, D1Rule, InvalidPolicy, PixelRule, Prepared, Protocol,
    ProtocolName, Region,
};
use stereoflow::evaluation::scores::{summarize, ImageScore, RegionScore};
use stereoflow::io::DisparityMap;

fn rule(thresholds: &[f32], d1: Option<D1Rule>) -> PixelRule {
    PixelRule {
        thresholds: thresholds.to_vec(),
        labels: thresholds.to_vec(),
        d1,
        gt_max: None,
        keep_errors: true,
    }
}

fn prepared(values: Vec<f32>) -> Prepared {
    let valid = values.iter().map(|v| v.is_finite()).collect();
    Prepared {
        values: DisparityMap::new(values.len(), 1, values),
        valid,
    }
}

fn row(values: Vec<f32>) -> DisparityMap {
    DisparityMap::new(values.len(), 1, values)
}

const KITTI_D1: D1Rule = D1Rule::Kitti {
    abs: 3.0,
    rel: 0.05,
};

#[test]
fn d1_five_percent_boundary_above_60px() {
    // gt 100: |e| = 5 is exactly 5% (not an outlier), 5.5 is; gt 80: 4 px is exactly 5%.
    // gt 40: 3 px is not > 3 (not an outlier), 3.5 px is (8.75%).
    let gt = row(vec![100.0, 100.0, 80.0, 80.0, 40.0, 40.0, 60.0]);
    let pred = prepared(vec![105.0, 105.5, 84.0, 84.5, 43.0, 43.5, 63.25]);
    let acc = metrics::score(&gt, &pred, None, &rule(&[3.0], Some(KITTI_D1)));
    // Outliers: 105.5 (5.5/100), 84.5 (4.5/80), 43.5 (3.5/40), 63.25 (3.25/60 = 5.4%).
    assert_eq!(acc.d1, 4);
    // The papers' variant counts every |e| > 3: all but 43.0.
    let paper = metrics::score(&gt, &pred, None, &rule(&[3.0], Some(D1Rule::Abs(3.0))));
    assert_eq!(paper.d1, 6);
    assert_eq!(paper.bad, vec![6]);
}

#[test]
fn inf_and_nan_predictions_under_each_policy() {
    let gt = row(vec![10.0, 10.0, 10.0, 10.0]);
    let pred = prepared(vec![10.5, 13.0, f32::INFINITY, f32::NAN]);
    let r = rule(&[1.0], None);
    let acc = metrics::score(&gt, &pred, None, &r);
    assert_eq!((acc.total, acc.valid, acc.bad[0]), (4, 2, 1));
    // Middlebury SDK: bad over all evaluated pixels, invalid separate, totbad = both.
    let m = metrics::derive(&acc, &r, InvalidPolicy::CountAsBad, false).unwrap();
    assert_close(metric(&m, "bad_1.0"), 25.0, 1e-12, "bad");
    assert_close(metric(&m, "invalid"), 50.0, 1e-12, "invalid");
    assert_close(metric(&m, "totbad_1.0"), 75.0, 1e-12, "totbad");
    assert_close(metric(&m, "epe"), 1.75, 1e-12, "epe over valid pixels only");
    // ETH3D: not estimated pixels are left out; coverage says how many.
    let m = metrics::derive(&acc, &r, InvalidPolicy::Exclude, true).unwrap();
    assert_close(metric(&m, "bad_1.0"), 50.0, 1e-12, "bad over estimated");
    assert_close(metric(&m, "coverage"), 50.0, 1e-12, "coverage");
    assert_close(
        metric(&m, "rmse"),
        ((0.25 + 9.0) / 2.0f64).sqrt(),
        1e-12,
        "rmse",
    );
}

#[test]
fn kitti_zero_pixels_and_background_interpolation() {
    // Row: interior gap takes min of its neighbours; edges are extended.
    let inv = f32::INFINITY;
    let m = DisparityMap::new(7, 1, vec![inv, 4.0, inv, inv, 9.0, 2.0, inv]);
    let f = kitti::interpolate_background(&m);
    assert_eq!(f.data, vec![4.0, 4.0, 4.0, 4.0, 9.0, 2.0, 2.0]);
    // Negative and NaN are invalid for the devkit. Rows with nothing valid are
    // filled only by the column extension above the first / below the last
    // valid row; an empty row between valid rows stays -1, as in the devkit.
    let m = DisparityMap::new(
        3,
        4,
        vec![
            inv,
            inv,
            inv,
            1.0,
            2.0,
            3.0,
            -1.0,
            f32::NAN,
            inv,
            7.0,
            8.0,
            9.0,
        ],
    );
    let f = kitti::interpolate_background(&m);
    assert_eq!(
        f.data,
        vec![1.0, 2.0, 3.0, 1.0, 2.0, 3.0, -1.0, -1.0, -1.0, 7.0, 8.0, 9.0]
    );
    // Nothing valid at all: stays -1 (what the devkit then scores).
    let f = kitti::interpolate_background(&DisparityMap::new(2, 1, vec![inv, inv]));
    assert_eq!(f.data, vec![-1.0, -1.0]);
    // Zero ground truth pixels (KITTI's invalid) are not scored: decode gives +inf.
    let gt = row(vec![stereoflow::io::kitti_png::decode_value(0), 10.0]);
    let acc = metrics::score(
        &gt,
        &prepared(vec![0.0, 10.0]),
        None,
        &rule(&[3.0], Some(KITTI_D1)),
    );
    assert_eq!(acc.total, 1);
}

#[test]
fn middlebury_upsampling_by_2_and_4() {
    assert_eq!(
        middlebury::resolution_factor((50, 30), (100, 60)).unwrap(),
        2
    );
    assert_eq!(
        middlebury::resolution_factor((25, 15), (100, 60)).unwrap(),
        4
    );
    assert_eq!(
        middlebury::resolution_factor((100, 60), (100, 60)).unwrap(),
        1
    );
    assert!(middlebury::resolution_factor((33, 20), (100, 60)).is_err());
    assert!(middlebury::resolution_factor((50, 31), (100, 60)).is_err());
    let h = DisparityMap::new(2, 1, vec![1.5, f32::INFINITY]);
    let f = middlebury::upsample_nearest(&h, 2);
    assert_eq!((f.width, f.height), (4, 2));
    assert_eq!(
        f.data,
        vec![
            3.0,
            3.0,
            f32::INFINITY,
            f32::INFINITY,
            3.0,
            3.0,
            f32::INFINITY,
            f32::INFINITY
        ]
    );
    let q = middlebury::upsample_nearest(&DisparityMap::new(1, 1, vec![2.0]), 4);
    assert_eq!(q.data, vec![8.0; 16]);
}

#[test]
fn ground_truth_entirely_filtered_out() {
    let gt = row(vec![200.0, 300.0]);
    let mut r = rule(&[1.0], None);
    r.gt_max = Some(192.0);
    let acc = metrics::score(&gt, &prepared(vec![0.0, 0.0]), None, &r);
    assert_eq!(acc.total, 0);
    assert!(metrics::derive(&acc, &r, InvalidPolicy::CountAsBad, false).is_none());
}

#[test]
fn eth3d_quantiles_index_rule() {
    let errors: Vec<f32> = (0..100).map(|i| i as f32).rev().collect();
    assert_eq!(quantile::quantile(&errors, 0.5), 50.0);
    assert_eq!(quantile::quantile(&errors, 0.9), 90.0);
    assert_eq!(quantile::quantile(&errors, 0.99), 99.0);
    // floor(n * q) with no interpolation: n = 3 -> index 1 for A50, 2 for A90.
    assert_eq!(quantile::quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
    assert_eq!(quantile::quantile(&[3.0, 1.0, 2.0], 0.9), 3.0);
    assert!(quantile::quantile(&[], 0.5).is_nan());
}

fn image(id: &str, gt: Vec<f32>, pred: Vec<f32>, p: &Protocol) -> ImageScore {
    let r = p.pixel_rule();
    let acc = metrics::score(&row(gt), &prepared(pred), None, &r);
    let m = metrics::derive(&acc, &r, p.invalid, p.quantiles);
    ImageScore {
        id: id.into(),
        index: 0,
        regions: vec![RegionScore {
            region: Region::All,
            acc,
            est: None,
            metrics: m,
        }],
        pictures: None,
    }
}

#[test]
fn pixel_pooling_versus_image_mean() {
    // Image A: one pixel, error 10. Image B: three pixels, error 0.
    // Image C: ground truth all >= 192 (filtered out by the papers' protocol).
    let folder_official = Protocol::new(DatasetKind::Folder, ProtocolName::Official, 1).unwrap();
    let folder_paper = Protocol::new(DatasetKind::Folder, ProtocolName::Igev, 1).unwrap();
    for (p, epe, bad) in [(&folder_official, 2.5, 25.0), (&folder_paper, 5.0, 50.0)] {
        let images = vec![
            image("a", vec![20.0], vec![30.0], p),
            image("b", vec![5.0, 5.0, 5.0], vec![5.0, 5.0, 5.0], p),
            image("c", vec![250.0, 250.0], vec![0.0, 0.0], p),
        ];
        let s = summarize(&images, Region::All, p).unwrap();
        let epe_expected = if p.gt_max.is_none() {
            // Official folder protocol keeps image c: errors 10, 0, 0, 0, 250, 250.
            (10.0 + 500.0) / 6.0
        } else {
            epe
        };
        let bad_expected = if p.gt_max.is_none() { 300.0 / 6.0 } else { bad };
        assert_close(
            metric(&s, "epe"),
            epe_expected,
            1e-12,
            &format!("{} epe", p.name),
        );
        assert_close(
            metric(&s, "bad_1.0"),
            bad_expected,
            1e-12,
            &format!("{} bad", p.name),
        );
    }
}

#[test]
fn papers_pool_d1_over_pixels_but_epe_over_images() {
    // RAFT-Stereo's KITTI script: EPE per image then averaged; D1 concatenated.
    let p = Protocol::new(DatasetKind::Kitti2015, ProtocolName::Raft, 1).unwrap();
    let images = vec![
        image("a", vec![20.0], vec![30.0], &p),
        image("b", vec![5.0, 5.0, 5.0], vec![5.0, 5.0, 5.0], &p),
    ];
    let s = summarize(&images, Region::All, &p).unwrap();
    assert_close(metric(&s, "epe"), 5.0, 1e-12, "epe image mean");
    assert_close(metric(&s, "d1"), 25.0, 1e-12, "d1 pixel pooled");
}

#[test]
fn protocol_descriptions_say_what_they_do() {
    use clap::ValueEnum;
    for &kind in DatasetKind::value_variants() {
        for &name in ProtocolName::value_variants() {
            let p = Protocol::new(kind, name, 1).unwrap();
            let d = p.describe();
            for key in [
                "masks",
                "disparity_filter",
                "pooling",
                "thresholds",
                "resolution_rule",
            ] {
                assert!(d.get(key).is_some(), "{kind:?}/{name:?} lacks {key}");
            }
        }
    }
    assert!(ProtocolName::parse("nonsense").is_err());
    // Middlebury official at Q compares 2.0 at 0.5.
    let q = Protocol::new(DatasetKind::Middlebury, ProtocolName::Official, 4).unwrap();
    let r = q.pixel_rule();
    assert_eq!(r.labels, vec![0.5, 1.0, 2.0, 4.0]);
    assert_eq!(r.thresholds, vec![0.125, 0.25, 0.5, 1.0]);
    assert_eq!(metrics::threshold_key("bad", 2.0), "bad_2.0");
    assert_eq!(metrics::threshold_key("bad", 0.5), "bad_0.5");
}

/// `eval` reads `<id>.std.<ext>` beside a prediction: a spread equal to the error
/// ranks it perfectly (AUSE 0, Spearman 1); a constant one is uninformative.
#[test]
fn uncertainty_beside_predictions_is_scored() {
    use stereoflow::datasets::{DatasetKind, DatasetSpec};
    use stereoflow::eval::{self, EvalJob};
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("data");
    let pred = d.path().join("pred");
    write_rgb(&root.join("im0.png"), 8, 4);
    write_rgb(&root.join("im1.png"), 8, 4);
    write_pfm(&root.join("gt.pfm"), &map_from_fn(8, 4, |_, _| 10.0));
    let p = map_from_fn(8, 4, |x, y| 10.0 + (x + 8 * y) as f32 * 0.25);
    write_pfm(&pred.join("im0.pfm"), &p);
    let run = || {
        let job = EvalJob {
            kind: DatasetKind::Folder,
            spec: DatasetSpec {
                root: root.clone(),
                left: Some(root.join("im0.png").to_string_lossy().into()),
                right: Some(root.join("im1.png").to_string_lossy().into()),
                gt: Some(root.join("gt.pfm").to_string_lossy().into()),
                ..Default::default()
            },
            protocol: ProtocolName::Official,
            thresholds: None,
            pred_dir: pred.clone(),
            model: None,
            save_dir: None,
            skip_missing: false,
            shard: None,
            result_files: vec![],
            error_maps: None,
            report_dir: None,
            progress: false,
        };
        let r = eval::run(&job).unwrap();
        r.summary[0].1.clone().unwrap()
    };
    assert!(
        run().iter().all(|(k, _)| k != "ause"),
        "no spread file, no uncertainty metrics"
    );
    write_pfm(
        &pred.join("im0.std.pfm"),
        &map_from_fn(8, 4, |x, y| (x + 8 * y) as f32),
    );
    let m = run();
    assert_eq!(metric(&m, "ause"), 0.0);
    assert!((metric(&m, "spearman") - 1.0).abs() < 1e-12);
    assert!(metric(&m, "ause_random") > 1.0);
    write_pfm(&pred.join("im0.std.pfm"), &map_from_fn(8, 4, |_, _| 1.0));
    let m = run();
    assert!(
        metric(&m, "spearman").is_nan(),
        "a constant spread has no rank correlation"
    );
    assert_eq!(metric(&m, "auroc"), 0.5, "a constant spread is chance");
    // The errors are 0.25 px steps (0 .. 7.75): 9 of 32 pixels are within 2 px (2.0 itself
    // is right). A confidence falling with the error ranks perfectly: AUSE 0, AUROC 1,
    // Spearman -1; the spread's keys stay as they were.
    write_pfm(
        &pred.join("im0.conf.pfm"),
        &map_from_fn(8, 4, |x, y| 1.0 / (1.0 + (x + 8 * y) as f32)),
    );
    let m = run();
    assert_eq!(metric(&m, "conf_ause"), 0.0);
    assert_eq!(metric(&m, "conf_auroc"), 1.0);
    assert!((metric(&m, "conf_spearman") + 1.0).abs() < 1e-12);
    assert_eq!(metric(&m, "conf_ause_random"), metric(&m, "ause_random"));
    assert_eq!(metric(&m, "auroc"), 0.5);
    // Reversed: the surest pixels are the wrong ones.
    write_pfm(
        &pred.join("im0.conf.pfm"),
        &map_from_fn(8, 4, |x, y| (x + 8 * y) as f32),
    );
    let m = run();
    assert_eq!(metric(&m, "conf_auroc"), 0.0);
    assert!(metric(&m, "conf_ause") > metric(&m, "conf_ause_random"));
}
