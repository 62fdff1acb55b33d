//! Tracker speed, one thread: ms per frame of the default and original configurations on a
//! synthetic textured-plane sequence at 320x256 and 640x480 (the targets: 5 ms and
//! 20 ms per frame for the default). One iteration tracks a 12-frame sequence from a fresh
//! tracker (keyframe creation included), so time / 12 is the cost of a frame.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use edam::geometry::Pose;
use edam::image::{DepthImage, Rgb8Image};
use edam::tracking::testkit::{TexturedPlane, camera, render};
use edam::tracking::{FrameInput, Tracker, TrackerConfig};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

const FRAMES: usize = 12;

fn sequence(width: u32, height: u32) -> Vec<(Rgb8Image, DepthImage)> {
    let cam = camera(width, height);
    let plane = TexturedPlane::default();
    // About 0.6 mm and 0.4 degrees per frame, a brisk endoscope motion at 25 Hz.
    let step = Pose::from_parts(
        Translation3::new(0.0004, -0.0002, 0.0004),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.004, 0.005, -0.003)),
    );
    let mut pose = Pose::identity();
    (0..FRAMES)
        .map(|_| {
            let frame = render(&plane, &cam, &pose, 1.0, 0.0);
            pose *= step;
            frame
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    // One thread: criterion runs inside a single-thread rayon pool, and the tracker's own
    // sequential mode avoids chunk scheduling overhead.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let mut group = c.benchmark_group("track_frame_1thread");
    group.throughput(Throughput::Elements(FRAMES as u64));
    group.sample_size(20);
    for (w, h) in [(320u32, 256u32), (640, 480)] {
        let frames = sequence(w, h);
        for (name, base) in [
            ("default", TrackerConfig::default()),
            ("original", TrackerConfig::original()),
        ] {
            let config = TrackerConfig {
                parallel: false,
                ..base
            };
            let id = format!("{name}_{w}x{h}");
            let mut tracker = Tracker::new(camera(w, h), config).expect("valid config");
            group.bench_function(&id, |b| {
                b.iter(|| {
                    pool.install(|| {
                        tracker.reset();
                        for (i, (color, depth)) in frames.iter().enumerate() {
                            let r = tracker
                                .track(&FrameInput {
                                    frame_index: i,
                                    timestamp_s: i as f64 * 0.04,
                                    color,
                                    depth_m: Some(depth),
                                })
                                .expect("sizes match");
                            std::hint::black_box(r);
                        }
                    })
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
