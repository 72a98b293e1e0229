//! The kernels that replace a composition of candle ops, against that composition
//! (`engine::ops::*_composed`, the path other devices take) over several shapes.

use candle_core::{DType, Device, Tensor};
use stereoflow::engine::ops;
use stereoflow::kernels::fused::{
    add_conv1x1_relu_in_place, combined_volume, convex_upsample, groupwise_volume, pool_last,
};
use stereoflow::kernels::movement::{concat_volume, pad_replicate};
use stereoflow::kernels::testing::{max_diff, values};
use stereoflow::kernels::{lk_normalize, lk_step, resize_bilinear, warp_uncertainty};

#[test]
fn groupwise_volume_matches_the_composition_exactly() {
    let dev = candle_core::Device::Cpu;
    for (seed, &((b, c, h, w), d, g)) in [
        ((1, 8, 3, 7), 4, 2),
        ((2, 6, 2, 5), 8, 3),
        ((1, 4, 1, 1), 2, 4),
        ((1, 4, 4, 9), 9, 1),
        ((2, 12, 3, 6), 3, 4),
    ]
    .iter()
    .enumerate()
    {
        let fl =
            Tensor::from_vec(values(b * c * h * w, seed as u64 + 31), (b, c, h, w), &dev).unwrap();
        let fr =
            Tensor::from_vec(values(b * c * h * w, seed as u64 + 41), (b, c, h, w), &dev).unwrap();
        let want = ops::groupwise_volume_composed(&fl, &fr, d, g).unwrap();
        let got = groupwise_volume(&fl, &fr, d, g).unwrap().unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(max_diff(&got, &want), 0.0, "{:?}", (b, c, h, w, d, g));
        // Strided inputs.
        let flt = strided(&fl);
        assert_eq!(
            max_diff(&groupwise_volume(&flt, &fr, d, g).unwrap().unwrap(), &want),
            0.0
        );
    }
    // Shapes the composition takes instead: groups that do not divide the channels.
    let x = Tensor::zeros((1, 6, 2, 2), DType::F32, &dev).unwrap();
    assert!(groupwise_volume(&x, &x, 2, 4).unwrap().is_none());
}

#[test]
fn combined_volume_matches_its_two_parts_exactly() {
    let dev = candle_core::Device::Cpu;
    // (B, C, P, H, W), candidates, groups: candidates past the width, one group, one row.
    for (seed, &((b, c, pc, h, w), d, g)) in [
        ((1, 8, 2, 3, 7), 4, 2),
        ((2, 6, 3, 2, 5), 8, 3),
        ((1, 4, 1, 1, 1), 2, 4),
        ((1, 4, 2, 4, 9), 9, 1),
        ((2, 12, 4, 3, 6), 3, 4),
    ]
    .iter()
    .enumerate()
    {
        let m = Tensor::from_vec(
            values(2 * b * c * h * w, seed as u64 + 51),
            (2 * b, c, h, w),
            &dev,
        )
        .unwrap();
        let p = Tensor::from_vec(
            values(2 * b * pc * h * w, seed as u64 + 61),
            (2 * b, pc, h, w),
            &dev,
        )
        .unwrap();
        let want = ops::combined_volume_composed(&m, &p, d, g).unwrap();
        let got = combined_volume(&m, &p, d, g).unwrap().unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(got.dims()[1], g + 2 * pc);
        assert_eq!(max_diff(&got, &want), 0.0, "{:?}", (b, c, pc, h, w, d, g));
        // Strided inputs.
        let mt = strided(&m);
        assert_eq!(
            max_diff(&combined_volume(&mt, &p, d, g).unwrap().unwrap(), &want),
            0.0
        );
    }
    // Shapes the composition takes instead: an odd batch, groups that do not divide C.
    let x = Tensor::zeros((1, 4, 2, 2), DType::F32, &dev).unwrap();
    assert!(combined_volume(&x, &x, 2, 2).unwrap().is_none());
    let x = Tensor::zeros((2, 6, 2, 2), DType::F32, &dev).unwrap();
    assert!(combined_volume(&x, &x, 2, 4).unwrap().is_none());
}

/// The residual shortcut added a chunk of pixels at a time, against candle's 1x1 conv,
/// (instance norm), add and ReLU: with and without bias and norm, planes shorter and longer
/// than a chunk, a batch of two.
#[test]
fn conv1x1_shortcut_matches_the_composition() {
    let dev = candle_core::Device::Cpu;
    for (seed, &(b, cin, cout, h, w)) in [
        (1, 3, 5, 7, 4),
        (2, 8, 16, 9, 13),
        (1, 8, 16, 61, 70),
        (1, 1, 1, 1, 1),
        (2, 4, 6, 50, 83),
    ]
    .iter()
    .enumerate()
    {
        let s = seed as u64;
        let x = Tensor::from_vec(values(b * cin * h * w, s + 71), (b, cin, h, w), &dev).unwrap();
        let y = Tensor::from_vec(values(b * cout * h * w, s + 81), (b, cout, h, w), &dev).unwrap();
        let wt = Tensor::from_vec(values(cout * cin, s + 91), (cout, cin, 1, 1), &dev).unwrap();
        let bias = Tensor::from_vec(values(cout, s + 101), cout, &dev).unwrap();
        for (with_bias, eps) in [
            (true, None),
            (false, None),
            (true, Some(1e-5)),
            (false, Some(1e-5)),
        ] {
            let mut z = x.conv2d(&wt, 0, 1, 1, 1).unwrap();
            if with_bias {
                z = z
                    .broadcast_add(&bias.reshape((1, cout, 1, 1)).unwrap())
                    .unwrap();
            }
            if let Some(eps) = eps {
                let mean = z.mean_keepdim((2, 3)).unwrap();
                let centered = z.broadcast_sub(&mean).unwrap();
                let var = centered.sqr().unwrap().mean_keepdim((2, 3)).unwrap();
                z = centered
                    .broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
                    .unwrap();
            }
            let want = (&y + z).unwrap().relu().unwrap();
            let got = add_conv1x1_relu_in_place(
                y.copy().unwrap(),
                &x,
                &wt,
                with_bias.then_some(&bias),
                eps,
            )
            .unwrap();
            let scale = values_max(&want).max(1.0);
            let diff = max_diff(&got, &want);
            assert!(
                diff <= 2e-5 * scale,
                "{:?} bias {with_bias} eps {eps:?}: max diff {diff}",
                (b, cin, cout, h, w)
            );
        }
    }
}

/// The same values as `t` (N, C, H, W) in a layout that is not contiguous: the transpose
/// of its contiguous transpose.
fn strided(t: &Tensor) -> Tensor {
    t.transpose(2, 3)
        .unwrap()
        .contiguous()
        .unwrap()
        .transpose(2, 3)
        .unwrap()
}

fn values_max(t: &Tensor) -> f32 {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .fold(0f32, |m, v| m.max(v.abs()))
}

#[test]
fn pool_last_matches_the_composition_exactly() {
    let dev = candle_core::Device::Cpu;
    for (seed, dims) in [
        vec![3usize, 4, 9],
        vec![2, 8],
        vec![5, 2],
        vec![1, 1, 3],
        vec![4, 3000],
    ]
    .into_iter()
    .enumerate()
    {
        let n: usize = dims.iter().product();
        let v = Tensor::from_vec(values(n, seed as u64 + 51), dims.clone(), &dev).unwrap();
        let want = ops::pool_last_composed(&v).unwrap();
        let got = pool_last(&v).unwrap().unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(max_diff(&got, &want), 0.0, "{dims:?}");
    }
    let one = Tensor::zeros((2, 1), DType::F32, &dev).unwrap();
    assert!(pool_last(&one).unwrap().is_none());
}

/// The fused convex upsampling against the composition: factors 1, 2, 4 and 8, a batch
/// of two, odd sizes (border neighbours zero), large logits (the max subtraction), a
/// one-pixel map, and a non-contiguous mask.
#[test]
fn convex_upsample_matches_the_composition() {
    let dev = Device::Cpu;
    for (i, &(b, h, w, f)) in [
        (1, 5, 7, 4),
        (2, 3, 9, 2),
        (1, 6, 4, 8),
        (1, 1, 1, 4),
        (1, 4, 5, 1),
    ]
    .iter()
    .enumerate()
    {
        let seed = 1700 + 3 * i as u64;
        let disp = Tensor::from_vec(values(b * h * w, seed), (b, 1, h, w), &dev)
            .unwrap()
            .affine(30.0, 40.0)
            .unwrap();
        let mask = (Tensor::from_vec(
            values(b * 9 * f * f * h * w, seed + 1),
            (b, 9 * f * f, h, w),
            &dev,
        )
        .unwrap()
            * 20.0)
            .unwrap();
        let want = ops::convex_upsample_composed(&disp, &mask, f).unwrap();
        let got = convex_upsample(&disp, &mask, f).unwrap().unwrap();
        assert_eq!(got.dims(), &[b, 1, f * h, f * w]);
        // Relative to the output's scale (f times the disparity, up to 560 px here).
        let scale = want
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .max(1.0);
        let d = max_diff(&got, &want);
        assert!(d <= 1e-6 * scale, "case {i}: max diff {d} at scale {scale}");
    }
    // A mask view with other strides (its transpose's transpose).
    let (h, w, f) = (6, 5, 2);
    let disp = Tensor::from_vec(values(h * w, 9), (1, 1, h, w), &dev).unwrap();
    let mask = Tensor::from_vec(values(36 * h * w, 10), (1, 36, w, h), &dev)
        .unwrap()
        .transpose(2, 3)
        .unwrap();
    let d = max_diff(
        &convex_upsample(&disp, &mask, f).unwrap().unwrap(),
        &ops::convex_upsample_composed(&disp, &mask, f).unwrap(),
    );
    assert!(d <= 1e-5, "strided mask: max diff {d}");
}

/// The host LK normalisation and step against their candle composition (both f64): odd
/// sizes, one-pixel images, disparities past both ends, flat (replicate-padded) regions,
/// seams between the bands the host kernels stream.
#[test]
fn lk_step_matches_the_composition() {
    let dev = Device::Cpu;
    for (seed, &(b, c, h, w)) in [
        (1, 3, 12, 17),
        (2, 3, 9, 8),
        (1, 1, 1, 1),
        (1, 3, 3, 40),
        (1, 2, 20, 5),
        // taller than a band of the host kernels' streamed box means
        (1, 3, 150, 9),
    ]
    .iter()
    .enumerate()
    {
        let img = |s: u64| {
            let v: Vec<f32> = values(b * c * h * w, s)
                .iter()
                .map(|v| ((v + 1.0) * 127.5).round())
                .collect();
            // a flat band (what replicate padding makes) in the top rows
            let v: Vec<f32> = v
                .iter()
                .enumerate()
                .map(|(i, &x)| if (i / w) % h < h / 4 { 100.0 } else { x })
                .collect();
            Tensor::from_vec(v, (b, c, h, w), &dev).unwrap()
        };
        let (l, r) = (img(seed as u64 + 11), img(seed as u64 + 21));
        let d: Vec<f32> = values(b * h * w, seed as u64 + 31)
            .iter()
            .map(|v| v * (w as f32 + 2.0))
            .collect();
        let disp = Tensor::from_vec(d, (b, 1, h, w), &dev).unwrap();
        let (nl, nr) = (
            lk_normalize(&l, 7, 0.02).unwrap().unwrap(),
            lk_normalize(&r, 7, 0.02).unwrap().unwrap(),
        );
        let got = lk_step(&nl, &nr, &disp, 7, 0.01, 2.0).unwrap().unwrap();
        let images = ops::LkImages::composed(&l, &r).unwrap();
        assert!(
            max_diff(
                &nl.to_dtype(DType::F32).unwrap(),
                &images.left.to_dtype(DType::F32).unwrap()
            ) <= 1e-6
        );
        let want = ops::lk_step_composed(&images, &disp).unwrap();
        assert!(
            max_diff(&got, &want) <= 1e-6,
            "{} (case {:?})",
            max_diff(&got, &want),
            (b, c, h, w)
        );
    }
}

#[test]
fn warp_uncertainty_matches_the_composition_exactly() {
    let dev = Device::Cpu;
    for (seed, &(b, c, h, w)) in [(1, 3, 4, 9), (2, 3, 3, 17), (1, 1, 1, 1), (1, 3, 2, 2)]
        .iter()
        .enumerate()
    {
        let img = |s: u64| {
            Tensor::from_vec(
                values(b * c * h * w, s)
                    .iter()
                    .map(|v| ((v + 1.0) * 127.5).round())
                    .collect::<Vec<f32>>(),
                (b, c, h, w),
                &dev,
            )
            .unwrap()
        };
        let (l, r) = (img(seed as u64 + 81), img(seed as u64 + 91));
        // Disparities through the row and past both ends, fractional, plus a NaN.
        let mut d: Vec<f32> = values(b * h * w, seed as u64 + 7)
            .iter()
            .map(|v| v * (w as f32 + 2.0))
            .collect();
        d[0] = f32::NAN;
        let disp = Tensor::from_vec(d, (b, 1, h, w), &dev).unwrap();
        let want = ops::warp_uncertainty_composed(&l, &r, &disp)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let got = warp_uncertainty(&l, &r, &disp)
            .unwrap()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(got.len(), want.len());
        for (g, e) in got.iter().zip(&want) {
            assert!(
                g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                "{g} vs {e} (case {:?})",
                (b, c, h, w)
            );
        }
    }
}

/// The resize kernel equals the candle composition bit for bit, up and down, one or
/// both axes, for a strided input too.
#[test]
fn resize_matches_the_composition_exactly() {
    let dev = Device::Cpu;
    let x = Tensor::from_vec(values(2 * 3 * 13 * 17, 77), (2, 3, 13, 17), &dev).unwrap();
    let xt = strided(&x);
    for &(h, w) in &[(26, 34), (7, 9), (13, 40), (30, 17), (1, 5), (13, 17)] {
        let want = ops::resize_bilinear_composed(&x, h, w).unwrap();
        for input in [&x, &xt] {
            let got = resize_bilinear(input, h, w).unwrap().unwrap();
            assert_eq!(got.dims(), want.dims());
            let diff = max_diff(&got, &want);
            assert_eq!(diff, 0.0, "{h}x{w}");
        }
    }
}

#[test]
fn pad_replicate_matches_the_composition() {
    let dev = candle_core::Device::Cpu;
    for (seed, &((b, c, h, w), pads)) in [
        ((1, 3, 5, 7), [1, 2, 0, 3]),
        ((2, 1, 1, 1), [3, 4, 2, 5]),
        ((1, 2, 4, 4), [0, 0, 0, 0]),
        ((1, 3, 6, 2), [0, 2, 4, 0]),
    ]
    .iter()
    .enumerate()
    {
        let x =
            Tensor::from_vec(values(b * c * h * w, seed as u64 + 101), (b, c, h, w), &dev).unwrap();
        let want = ops::pad_replicate_composed(&x, pads).unwrap();
        let got = pad_replicate(&x, pads).unwrap().unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(max_diff(&got, &want), 0.0, "{:?}", (b, c, h, w, pads));
    }
}

#[test]
fn concat_volume_matches_the_composition() {
    let dev = candle_core::Device::Cpu;
    for (seed, &((b, c, h, w), d)) in [
        ((1, 2, 3, 7), 4),
        ((2, 3, 2, 5), 8),
        ((1, 1, 1, 1), 2),
        ((1, 4, 4, 9), 9),
    ]
    .iter()
    .enumerate()
    {
        let pl =
            Tensor::from_vec(values(b * c * h * w, seed as u64 + 61), (b, c, h, w), &dev).unwrap();
        let pr =
            Tensor::from_vec(values(b * c * h * w, seed as u64 + 71), (b, c, h, w), &dev).unwrap();
        let want = ops::concat_volume_composed(&pl, &pr, d).unwrap();
        let got = concat_volume(&pl, &pr, d).unwrap().unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(max_diff(&got, &want), 0.0, "{:?}", (b, c, h, w, d));
    }
}
