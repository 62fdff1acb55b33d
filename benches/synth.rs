//! Synthetic endoscopy benchmarks: one 320x256 frame of each scene with the default
//! co-located light (rasterise + shade + noise), on rayon and on one thread, and the
//! rasteriser alone. Target: at most 30 ms per frame on the 2-core development machine.

use criterion::{Criterion, criterion_group, criterion_main};
use edam::render::{RasterOutput, Rasterizer};
use edam::synth::{SceneKind, SynthBuffers, SynthConfig, SynthScene};
use std::hint::black_box;

fn scene(kind: SceneKind) -> SynthScene {
    let config = SynthConfig {
        scene: kind,
        ..SynthConfig::default()
    };
    SynthScene::new(&config).expect("the default config is valid")
}

fn bench_frames(c: &mut Criterion) {
    let mut group = c.benchmark_group("synth_frame_320x256");
    for (name, kind) in [("tube", SceneKind::Tube), ("surface", SceneKind::Surface)] {
        let scene = scene(kind);
        let mut frame = 0usize;
        let mut parallel = SynthBuffers::new(true);
        group.bench_function(format!("{name}/rayon"), |b| {
            b.iter(|| {
                frame = (frame + 1) % scene.len();
                black_box(
                    scene
                        .render(frame, &mut parallel)
                        .expect("renders")
                        .color
                        .len(),
                )
            })
        });
        let mut single = SynthBuffers::new(false);
        group.bench_function(format!("{name}/1-thread"), |b| {
            b.iter(|| {
                frame = (frame + 1) % scene.len();
                black_box(
                    scene
                        .render(frame, &mut single)
                        .expect("renders")
                        .color
                        .len(),
                )
            })
        });
    }
    group.finish();
}

fn bench_raster(c: &mut Criterion) {
    let mut group = c.benchmark_group("raster_320x256");
    for (name, kind) in [("tube", SceneKind::Tube), ("surface", SceneKind::Surface)] {
        let scene = scene(kind);
        let mut raster = Rasterizer::new();
        let mut out = RasterOutput::new(1, 1);
        let mut frame = 0usize;
        for parallel in [true, false] {
            let opts = scene.raster_options(parallel);
            let label = if parallel { "rayon" } else { "1-thread" };
            group.bench_function(format!("{name}/{label}"), |b| {
                b.iter(|| {
                    frame = (frame + 1) % scene.len();
                    let pose = scene.world_from_camera(frame).expect("in range");
                    let stats = raster
                        .render_mesh(scene.mesh(), scene.camera(), &pose, &opts, &mut out)
                        .expect("renders");
                    black_box(stats.pixels_covered)
                })
            });
        }
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(4));
    targets = bench_frames, bench_raster
}
criterion_main!(benches);
