//! Pre- and post-processing of the depth network on a 640x480 frame (issue 5 target: both
//! together at most 5 ms): black-border mask, resize to the 320x256 input tensor, and the
//! disparity-to-metric-depth upsampling; and the late-depth transfer into the newest frame
//! that the tracker node runs on its own thread (`depth::transfer`); and the stereo source's
//! semi-global matcher on a 640x480 pair, one and two threads (the headline figures against
//! OpenCV come from `bench/peers/stereo.py`). `cargo bench --bench depth_pre`.

use criterion::{Criterion, criterion_group, criterion_main};
use edam::depth::post::{DepthPostParams, depth_from_disparity};
use edam::depth::stereo::{StereoConfig, StereoMatcher, StereoOutput};
use edam::depth::transfer::transfer_depth;
use edam::geometry::{PinholeCamera, Pose};
use edam::image::{BlackBorderParams, Image, Rgb8Image, black_border_mask, resize_bilinear_rgb};

/// A textured 640x480 frame with a 35-pixel black border on the left and rounded dark
/// corners, like the da Vinci frames of Hamlyn.
fn frame() -> Rgb8Image {
    let (w, h) = (640u32, 480u32);
    let mut img = Image::new(w, h, [0u8; 3]);
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32, y as f32);
            let (dx, dy) = (fx - 320.0, fy - 240.0);
            let v = ((fx * 0.05).sin() * (fy * 0.07).cos() * 60.0 + 120.0) as u8;
            if x >= 35 && dx * dx / (360.0 * 360.0) + dy * dy / (300.0 * 300.0) < 1.0 {
                img.set(x, y, [v.saturating_add(40), v, v / 2]);
            }
        }
    }
    img
}

/// A rectified 640x480 pair: random blobs on a plane slanting from 20 to 30 px of disparity
/// left to right, with the same black border in both views.
fn stereo_pair() -> (Rgb8Image, Rgb8Image) {
    let (w, h) = (640u32, 480u32);
    // Value noise on a 3-px grid, bilinear, so that a fractional shift is well defined.
    let grid = |i: i64, j: i64| {
        let mut z = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (j as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 31)).wrapping_mul(0x94D0_49BB_1331_11EB);
        30.0 + 190.0 * ((z >> 40) as f32 / (1u64 << 24) as f32)
    };
    let tex = |x: f32, y: f32| {
        let (u, v) = (x / 3.0, y / 3.0);
        let (i, j) = (u.floor(), v.floor());
        let (a, b) = (u - i, v - j);
        let (i, j) = (i as i64, j as i64);
        let top = grid(i, j) * (1.0 - a) + grid(i + 1, j) * a;
        let bot = grid(i, j + 1) * (1.0 - a) + grid(i + 1, j + 1) * a;
        (top * (1.0 - b) + bot * b) as u8
    };
    let view = |shift: &dyn Fn(f32) -> f32| {
        let mut img = Image::new(w, h, [0u8; 3]);
        for y in 0..h {
            for x in 35..w {
                let v = tex(x as f32 + shift(x as f32), y as f32);
                img.set(x, y, [v, v, v]);
            }
        }
        img
    };
    // Right pixel xr sees the left point at x with d(x) = 20 + x / 64: x = (xr + 20) / (1 - 1/64).
    let left = view(&|_| 0.0);
    let right = view(&|xr| (xr + 20.0) / (1.0 - 1.0 / 64.0) - xr);
    (left, right)
}

fn bench(c: &mut Criterion) {
    let (left, right) = stereo_pair();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let mut m = StereoMatcher::new(StereoConfig::default()).expect("config");
        let mut out = StereoOutput::default();
        c.bench_function(
            &format!("stereo 640x480, 64 disparities, {threads} thread(s)"),
            |b| b.iter(|| pool.install(|| m.compute(&left, &right, 383.0, 0.0054, &mut out))),
        );
    }

    let f = frame();
    let mut mask = Image::new(1, 1, false);
    let params = BlackBorderParams::default();
    c.bench_function("black_border_mask 640x480", |b| {
        b.iter(|| black_border_mask(&f, &params, &mut mask))
    });
    let no_dilate = BlackBorderParams {
        dilate_px: 0,
        ..params
    };
    c.bench_function("black_border_mask 640x480, no dilation", |b| {
        b.iter(|| black_border_mask(&f, &no_dilate, &mut mask))
    });
    let mut input = vec![0.0f32; 3 * 320 * 256];
    c.bench_function("resize to 320x256 planar", |b| {
        b.iter(|| resize_bilinear_rgb(&f, 320, 256, &mut input))
    });
    let disp: Vec<f32> = (0..320 * 256)
        .map(|i| 0.2 + (i % 320) as f32 * 1e-3)
        .collect();
    let post = DepthPostParams::default();
    let mut depth = Image::new(640, 480, 0.0f32);
    black_border_mask(&f, &params, &mut mask);
    c.bench_function("depth_from_disparity 320x256 -> 640x480", |b| {
        b.iter(|| depth_from_disparity(&disp, 320, 256, &post, Some(&mask), &mut depth))
    });
    // A slanted surface 30-60 mm away, moved into a camera 2 mm and 2 degrees away (about
    // what 0.5 s of Hamlyn's motion is).
    let camera = PinholeCamera::new(383.0, 383.0, 320.0, 240.0, 640, 480).expect("camera");
    let mut slanted = Image::new(640, 480, 0.0f32);
    for y in 0..480 {
        for x in 0..640 {
            slanted.set(
                x,
                y,
                0.03 + 0.03 * x as f32 / 640.0 + 0.005 * y as f32 / 480.0,
            );
        }
    }
    let moved = Pose::new(
        nalgebra::Vector3::new(0.002, -0.001, 0.001),
        nalgebra::Vector3::new(0.02, -0.03, 0.01),
    );
    c.bench_function("transfer_depth 640x480", |b| {
        b.iter(|| transfer_depth(&camera, &slanted, &moved, f64::INFINITY))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
