//! Real data: the Hamlyn rectified01 folder loads through the dataset reader.

use super::kit::{edam, hamlyn_dir, run, text};
use edam::io::dataset::{DatasetLayout, DatasetOptions, open_dataset};

#[test]
fn hamlyn_rectified01_loads_with_metric_depth() {
    let Some(dir) = hamlyn_dir() else { return };
    let seq = open_dataset(&dir, &DatasetOptions::default()).expect("Hamlyn opens");
    assert_eq!(seq.layout, DatasetLayout::Hamlyn);
    assert_eq!(seq.len(), 600);
    assert_eq!((seq.camera.width, seq.camera.height), (640, 480));
    assert!((seq.camera.fx - 383.1901395).abs() < 1e-9);
    assert!(
        seq.frames
            .iter()
            .all(|f| f.depth_path.is_some() && f.right_path.is_some())
    );
    for i in [0, 299, 599] {
        let f = seq.load(i).expect("frame decodes");
        let d = f.depth_m.expect("depth");
        let mut valid: Vec<f32> = d.data().iter().copied().filter(|v| v.is_finite()).collect();
        valid.sort_by(f32::total_cmp);
        let median = valid[valid.len() / 2];
        // The README: the camera sees the abdominal wall at roughly 5-12 cm.
        assert!(
            (0.04..0.15).contains(&median),
            "frame {i}: median depth {median} m"
        );
        assert!(
            valid.len() > d.len() / 2,
            "frame {i}: {} valid pixels",
            valid.len()
        );
        assert_eq!(f.right.expect("right view").size(), (640, 480));
    }
}

#[test]
fn hamlyn_black_border_is_found() {
    let Some(dir) = hamlyn_dir() else { return };
    let seq = open_dataset(&dir, &DatasetOptions::default()).expect("Hamlyn opens");
    let f = seq.load(0).expect("frame decodes");
    let mut mask = edam::image::Image::new(1, 1, false);
    edam::image::black_border_mask(&f.color, &Default::default(), &mut mask);
    // The README: about 35 px on the left. Count border pixels in the middle row.
    let row = mask.row(240);
    let left = row.iter().take_while(|&&m| m).count();
    assert!((20..60).contains(&left), "left border {left} px");
    let fraction = mask.data().iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
    assert!(
        fraction < 0.25,
        "border covers {:.1} % of the image",
        fraction * 100.0
    );
}

#[test]
fn edam_info_reads_hamlyn() {
    let Some(dir) = hamlyn_dir() else { return };
    let out = run(edam().args(["info", "--json"]).arg(&dir));
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["frames"], 600);
    assert_eq!(v["frames_with_depth"], 600);
}
