//! Middlebury calib.txt: `Calib::read`, `number`/`ndisp`, and the one place the
//! tool uses ndisp: `eval::score_sample` under the official Middlebury protocol
//! (clamps predictions to [0, ndisp]), on a fixed 4x4 sample whose calib.txt is the input.
use stereoflow::datasets::middlebury::Calib;
use stereoflow::datasets::{DatasetKind, Sample};
use stereoflow::io::DisparityMap;
use stereoflow::evaluation::metrics::Protocol;

fn main() {
    let dir = stereoflow_fuzz::scratch_dir();
    let (w, h) = (4u32, 4u32);
    let view = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 60) as u8, (y * 60) as u8, 128]));
    view.save(dir.join("im0.png")).unwrap();
    view.save(dir.join("im1.png")).unwrap();
    let gt = DisparityMap::new(4, 4, (0..16).map(|i| i as f32).collect());
    stereoflow::io::pfm::write_pfm(&dir.join("disp0GT.pfm"), &gt).unwrap();
    let pred = DisparityMap::new(4, 4, (0..16).map(|i| i as f32 * 0.9 - 1.0).collect());
    let protocol = Protocol::new(DatasetKind::Middlebury, stereoflow::evaluation::metrics::ProtocolName::Official, 1).unwrap();
    let sample = Sample {
        id: "fuzz".into(),
        left: dir.join("im0.png"),
        right: dir.join("im1.png"),
        gt: Some(dir.join("disp0GT.pfm")),
        calib: Some(dir.join("calib.txt")),
        ..Default::default()
    };
    let pred_path = dir.join("pred.pfm");
    afl::fuzz!(|data: &[u8]| {
        let path = stereoflow_fuzz::write_input("calib.txt", data);
        if let Ok(c) = Calib::read(&path) {
            let _ = c.ndisp();
            for k in c.values.keys() {
                let _ = c.number(k);
            }
        }
        let _ = stereoflow::eval::score_sample(&sample, pred.clone(), &pred_path, &protocol, false, None);
    });
}
