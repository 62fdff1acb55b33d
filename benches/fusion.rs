//! TSDF fusion benchmarks on an analytic endoscopy-like scene: a capped tube (radius 12 mm,
//! end wall 80 mm ahead) seen from inside by a 320x256 camera with the Hamlyn intrinsics,
//! moving 0.1 mm per frame with a small wobble, at EDaM's 1 mm voxels and 5 mm truncation.
//!
//! - `integrate/320x256_1mm/{parallel,one_thread}`: one frame into a warm map;
//! - `remesh/keyframe`: re-meshing the chunks one new keyframe touched (`ChunkMesher::update`);
//! - `run/1200_frames`: 1200 integrations plus the final full mesh (the paper's ~7 s figure);
//! - `serialize/{to_bytes,unsealed}`: a map's bytes with and without the checksum.
//!
//! The groups ending in `_cpu` run on one thread and measure that thread's CPU time (from
//! `/proc/thread-self/schedstat`, Linux) instead of wall time: on a machine shared with other
//! jobs, wall time counts the time spent waiting for a core; CPU time does not. That clock
//! advances at scheduler ticks, so only batches of calls are timed with it.

use std::hint::black_box;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use edam::fusion::{ChunkMesher, TsdfConfig, TsdfVolume};
use edam::geometry::{PinholeCamera, Pose};
use edam::image::{DepthImage, Rgb8Image};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

const RADIUS_M: f64 = 0.012;
const END_WALL_M: f64 = 0.08;
const DISTINCT_FRAMES: usize = 100;

fn camera() -> PinholeCamera {
    PinholeCamera::new(383.1901395, 383.1901395, 155.966, 124.334, 320, 256).expect("valid")
}

/// Frame `i` of a back-and-forth path of `DISTINCT_FRAMES` poses.
fn pose(i: usize) -> Pose {
    let k = i % (2 * DISTINCT_FRAMES);
    let k = if k < DISTINCT_FRAMES {
        k
    } else {
        2 * DISTINCT_FRAMES - 1 - k
    } as f64;
    let t = Vector3::new(
        0.002 * (k * 0.05).sin(),
        0.0015 * (k * 0.07).cos(),
        1e-4 * k,
    );
    let r = UnitQuaternion::from_euler_angles(
        0.05 * (k * 0.03).sin(),
        0.05 * (k * 0.04).cos(),
        0.01 * k,
    );
    Pose::from_parts(Translation3::from(t), r)
}

/// Z-depth of the capped tube `x^2 + y^2 = R^2, z < END_WALL_M` seen from `world_from_camera`.
fn render(camera: &PinholeCamera, world_from_camera: &Pose) -> DepthImage {
    let mut depth = DepthImage::new(camera.width, camera.height, f32::NAN);
    let o = world_from_camera.translation.vector;
    for v in 0..camera.height {
        for u in 0..camera.width {
            let ray_c = camera.unproject(u as f64, v as f64, 1.0);
            let d = world_from_camera.rotation * ray_c;
            // Ray o + s d; wall: (ox + s dx)^2 + (oy + s dy)^2 = R^2, far root (inside).
            let a = d.x * d.x + d.y * d.y;
            let b = 2.0 * (o.x * d.x + o.y * d.y);
            let c = o.x * o.x + o.y * o.y - RADIUS_M * RADIUS_M;
            let mut s = f64::INFINITY;
            if a > 0.0 {
                let disc = b * b - 4.0 * a * c;
                if disc >= 0.0 {
                    s = (-b + disc.sqrt()) / (2.0 * a);
                }
            }
            if d.z > 0.0 {
                s = s.min((END_WALL_M - o.z) / d.z);
            }
            // s is the z-depth because ray_c.z = 1.
            if s.is_finite() && s > 0.0 {
                depth.set(u, v, s as f32);
            }
        }
    }
    depth
}

struct Scene {
    camera: PinholeCamera,
    depths: Vec<DepthImage>,
    color: Rgb8Image,
}

fn scene() -> Scene {
    let camera = camera();
    let depths = (0..DISTINCT_FRAMES)
        .map(|i| render(&camera, &pose(i)))
        .collect();
    Scene {
        camera,
        depths,
        color: Rgb8Image::new(camera.width, camera.height, [180, 90, 80]),
    }
}

fn frame(scene: &Scene, i: usize) -> (&DepthImage, Pose) {
    let k = i % (2 * DISTINCT_FRAMES);
    let k = if k < DISTINCT_FRAMES {
        k
    } else {
        2 * DISTINCT_FRAMES - 1 - k
    };
    (&scene.depths[k], pose(i))
}

fn warm_volume(scene: &Scene, parallel: bool, frames: usize) -> TsdfVolume {
    let mut volume = TsdfVolume::new(TsdfConfig {
        parallel,
        ..TsdfConfig::default()
    })
    .expect("valid config");
    for i in 0..frames {
        let (depth, pose) = frame(scene, i);
        volume
            .integrate(&scene.camera, &pose, depth, Some(&scene.color))
            .expect("integrates");
    }
    volume
}

/// CPU time of the calling thread, nanoseconds (Linux `schedstat`; 0 elsewhere).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// A criterion measurement of the benchmark thread's CPU time.
struct ThreadCpuTime;

struct NanosFormatter;

impl ValueFormatter for NanosFormatter {
    fn scale_values(&self, typical_ns: f64, values: &mut [f64]) -> &'static str {
        let (factor, unit) = if typical_ns < 1e3 {
            (1.0, "ns")
        } else if typical_ns < 1e6 {
            (1e-3, "us")
        } else if typical_ns < 1e9 {
            (1e-6, "ms")
        } else {
            (1e-9, "s")
        };
        values.iter_mut().for_each(|v| *v *= factor);
        unit
    }
    fn scale_throughputs(&self, _: f64, _: &Throughput, values: &mut [f64]) -> &'static str {
        values.iter_mut().for_each(|v| *v = 1e9 / *v);
        "iter/s"
    }
    fn scale_for_machines(&self, _: &mut [f64]) -> &'static str {
        "ns"
    }
}

impl Measurement for ThreadCpuTime {
    type Intermediate = u64;
    type Value = u64;
    fn start(&self) -> u64 {
        thread_cpu_ns()
    }
    fn end(&self, start: u64) -> u64 {
        thread_cpu_ns().saturating_sub(start)
    }
    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }
    fn zero(&self) -> u64 {
        0
    }
    fn to_f64(&self, value: &u64) -> f64 {
        *value as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &NanosFormatter
    }
}

fn cpu_benches(c: &mut Criterion<ThreadCpuTime>) {
    let scene = scene();
    let mut group = c.benchmark_group("integrate_cpu");
    let mut volume = warm_volume(&scene, false, 20);
    let mut i = 20;
    group.bench_function("320x256_1mm_one_thread", |b| {
        b.iter(|| {
            let (depth, pose) = frame(&scene, i);
            i += 1;
            black_box(
                volume
                    .integrate(&scene.camera, &pose, depth, Some(&scene.color))
                    .expect("integrates"),
            )
        })
    });
    group.finish();

    let mut group = c.benchmark_group("remesh_cpu");
    let mut base = warm_volume(&scene, false, 30);
    let mut mesher = ChunkMesher::new(4).expect("valid");
    mesher.update(&base);
    let (kf_depth, kf_pose) = frame(&scene, 40);
    group.bench_function("keyframe_one_thread", |b| {
        b.iter_batched(
            || {
                let mut volume = base.clone();
                volume
                    .integrate(&scene.camera, &kf_pose, kf_depth, Some(&scene.color))
                    .expect("integrates");
                (volume, mesher.clone())
            },
            |(volume, mut mesher)| black_box(mesher.update(&volume).len()),
            // The thread clock advances in scheduler ticks: time batches, not single calls.
            BatchSize::NumIterations(32),
        )
    });
    base.set_parallel(false);
    group.bench_function("full_mesh_one_thread", |b| {
        b.iter(|| black_box(base.extract_mesh().triangles.len()))
    });
    group.finish();

    let mut group = c.benchmark_group("run_cpu");
    group.sample_size(10);
    group.bench_function("1200_frames_one_thread", |b| {
        b.iter(|| {
            let volume = warm_volume(&scene, false, 1200);
            black_box(volume.extract_mesh().triangles.len())
        })
    });
    group.finish();
}

fn benches(c: &mut Criterion) {
    let scene = scene();
    {
        // Context for the figures: how much work one frame is.
        let mut volume = warm_volume(&scene, true, 20);
        let (depth, pose) = frame(&scene, 20);
        let stats = volume
            .integrate(&scene.camera, &pose, depth, Some(&scene.color))
            .expect("integrates");
        let valid = depth.data().iter().filter(|d| d.is_finite()).count();
        eprintln!(
            "scene: {valid} valid pixels; one frame visits {} blocks ({} voxels updated); map {} \
             blocks",
            stats.blocks_visited,
            stats.voxels_updated,
            volume.block_count()
        );
    }

    let mut group = c.benchmark_group("integrate/320x256_1mm");
    for (name, parallel) in [("parallel", true), ("one_thread", false)] {
        let mut volume = warm_volume(&scene, parallel, 20);
        let mut i = 20;
        group.bench_function(name, |b| {
            b.iter(|| {
                let (depth, pose) = frame(&scene, i);
                i += 1;
                black_box(
                    volume
                        .integrate(&scene.camera, &pose, depth, Some(&scene.color))
                        .expect("integrates"),
                )
            })
        });
    }
    group.finish();

    let mut group = c.benchmark_group("remesh");
    let base = warm_volume(&scene, true, 30);
    let mut mesher = ChunkMesher::new(4).expect("valid");
    mesher.update(&base);
    // The keyframe: 10 frames (1 mm) after the last fused one.
    let (kf_depth, kf_pose) = frame(&scene, 40);
    group.bench_function("keyframe", |b| {
        b.iter_batched(
            || {
                let mut volume = base.clone();
                volume
                    .integrate(&scene.camera, &kf_pose, kf_depth, Some(&scene.color))
                    .expect("integrates");
                (volume, mesher.clone())
            },
            |(volume, mut mesher)| black_box(mesher.update(&volume).len()),
            BatchSize::LargeInput,
        )
    });
    group.bench_function("full_mesh", |b| {
        b.iter(|| black_box(base.extract_mesh().triangles.len()))
    });
    group.finish();

    // Map snapshots (the fusion node writes one every few seconds): the bytes of a map of the
    // 1200-frame run, and the checksum that seals them (computed off the fusion loop).
    let mut group = c.benchmark_group("serialize");
    group.sample_size(10);
    let map = warm_volume(&scene, true, 1200);
    group.throughput(Throughput::Bytes(map.to_bytes().len() as u64));
    group.bench_function("to_bytes", |b| b.iter(|| black_box(map.to_bytes().len())));
    group.bench_function("unsealed", |b| {
        b.iter(|| black_box(map.to_unsealed_bytes(Vec::new())))
    });
    group.finish();

    let mut group = c.benchmark_group("run");
    group.sample_size(10);
    group.bench_function("1200_frames", |b| {
        b.iter(|| {
            let volume = warm_volume(&scene, true, 1200);
            black_box(volume.extract_mesh().triangles.len())
        })
    });
    group.finish();
}

criterion_group!(fusion, benches);
criterion_group! {
    name = fusion_cpu;
    config = Criterion::default().with_measurement(ThreadCpuTime);
    targets = cpu_benches
}
criterion_main!(fusion, fusion_cpu);
