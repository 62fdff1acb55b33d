//! Load tests: the whole node set pinned to one CPU and overloaded on purpose. A binary of its
//! own, because cargo runs test binaries one after another: nothing else runs beside these
//! tests, whose bounds are about this pipeline's own load. In the `integration` binary they
//! shared the cores with whatever test libtest ran beside them, and a tracker with a third of
//! its CPU missed the latency bound or lost frames (1 CI run in 4, 1 of 3 runs beside the
//! `cli`, `stereo`, `depth` and `datasets` tests; 0 of 20 alone).

// Helpers outside #[test] functions unwrap too: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

#[path = "../integration/kit.rs"]
#[allow(dead_code)]
mod kit;

use kit::{edam, netns, run, text};

/// The first CPU this process may run on (`Cpus_allowed_list` in /proc/self/status), so the
/// overload test pins to a CPU that exists in any container.
fn first_allowed_cpu() -> usize {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let list = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim();
    list.split([',', '-']).next().unwrap().parse().unwrap()
}

/// `edam bench pipeline` on a synthetic 90-frame 320x256 sequence played back and forth,
/// everything pinned to one CPU, with `args` added (rate, duration, bursts); its JSON report.
fn pipeline_on_one_cpu(dir: &Path, args: &[&str]) -> serde_json::Value {
    let cpu = first_allowed_cpu().to_string();
    let out = run(edam()
        .args(["bench", "pipeline", "--no-isolate", "--frames", "90"])
        .args([
            "--width", "320", "--height", "256", "--bounce", "--cpus", &cpu,
        ])
        .args(args)
        // The depth node's loop at the tracker's priority (its work stays niced): niced
        // whole on this one CPU it could not take in whole image/depth pairs at 180 Hz, and
        // paired nothing for 8 s in 1 of 12 runs (ARCHITECTURE.md, "The depth node's loop
        // and its work apart"). What is tested here is the tracker's overload handling.
        .args(["--nice", "depth=0"])
        .args(["--json", "--out"])
        .arg(dir));
    assert!(out.status.success(), "{}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("{r:#}");
    r
}

/// What a latency failure needs to be explained, from the bench's timelines in `dir`: the
/// poses later than `bound_ms` (when their images were sent, how late), and each node's
/// status in the seconds around them (the tracker's own image-to-pose and track times say
/// whether the time went to tracking or to the delivery; depth and fusion, to what else ran).
fn latency_tail(dir: &Path, bound_ms: f64) -> String {
    let Ok(csv) = std::fs::read_to_string(dir.join("poses.csv")) else {
        return format!("no {}", dir.join("poses.csv").display());
    };
    let late: Vec<(f64, f64)> = csv
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f.first()?.parse().ok()?, f.get(3)?.parse().ok()?))
        })
        .filter(|&(_, ms): &(f64, f64)| ms > bound_ms)
        .collect();
    let mut out = format!(
        "{} of {} poses later than {bound_ms} ms (image sent s, ms):",
        late.len(),
        csv.lines().count().saturating_sub(1)
    );
    for (s, ms) in late.iter().take(40) {
        out.push_str(&format!(" {s:.2}:{ms:.0}"));
    }
    let (Some(first), Some(last)) = (late.first(), late.last()) else {
        return out;
    };
    let (from, to) = (first.0 - 1.5, last.0 + 1.5);
    let history = std::fs::read_to_string(dir.join("status_history.jsonl")).unwrap_or_default();
    const KEYS: [&str; 12] = [
        "image_to_pose_ms_p99",
        "image_age_ms_p99",
        "track_ms_p99",
        "depth_frame_ms_p99",
        "depth_age_ms_p99",
        "busy_fraction",
        "images_skipped_overload",
        "images_missed",
        "lost",
        "keyframes",
        "keyframes_fused",
        "depth_ms_p99",
    ];
    for line in history.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let t = v["s"].as_f64().unwrap_or(f64::NAN);
        if !(from..=to).contains(&t) {
            continue;
        }
        out.push_str(&format!(
            "\n  {t:.2} s {}:",
            v["node"].as_str().unwrap_or("?")
        ));
        for k in KEYS {
            if let Some(x) = v["values"][k].as_str() {
                out.push_str(&format!(" {k}={x}"));
            }
        }
    }
    out
}

/// A counter of `node`'s final status in a `bench pipeline` report. Strict: every node
/// declares its counters, so a missing key is a typo or a counter that no longer exists,
/// not a zero.
fn status_count(r: &serde_json::Value, node: &str, key: &str) -> u64 {
    r["status"][node][key]
        .as_str()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("the status of {node} has no {key}: {r}"))
}

#[test]
fn overloaded_tracker_skips_to_the_newest_image_and_keeps_tracking() {
    if !netns::enter(
        module_path!(),
        "overloaded_tracker_skips_to_the_newest_image_and_keeps_tracking",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Overload on purpose: everything (nodes, camera, probe) on one CPU and a 180 Hz camera,
    // more images than the tracker can track there. (90 Hz stopped overloading a quiet
    // machine once the tracker ran each frame on one thread: 1 image skipped and no
    // overloaded period in a debug build; at 180 Hz, 508 of 1440 skipped, 7 periods.) (No --burn-cpu: a busy loop at the
    // tracker's priority leaves the niced depth node so little that no depth arrives.)
    let r = pipeline_on_one_cpu(dir.path(), &["--fps", "180", "--duration-s", "8"]);
    let count = |node: &str, key: &str| status_count(&r, node, key);
    let images = r["images"].as_u64().unwrap();
    let skipped = count("edam/tracker", "images_skipped_overload");
    // The tracker could not track every image: it took the newest and counted the others,
    // and said so on /edam/status.
    assert!(skipped > 0, "nothing skipped: not overloaded?\n{r}");
    assert!(count("edam/tracker", "overloaded_periods") > 0, "{r}");
    // Skipped is not missed: every image is accounted for, received (and tracked or skipped)
    // or counted as missed from the gap in the sequence. The camera stream is best effort, and
    // on one overloaded CPU a sample can be dropped before the tracker reads it (1 of 1440 in
    // a CI run with other work beside it): a few, counted, not a queue that loses hundreds.
    let received = count("edam/tracker", "images");
    let missed = count("edam/tracker", "images_missed");
    assert_eq!(received + missed, images, "{r}");
    assert!(
        missed * 100 <= images,
        "{missed} of {images} images missed\n{r}"
    );
    // The poses it published are fresh: a pose is one frame's tracking behind its image, not
    // a queue's. (Loose: one shared core, 37-41 ms when measured.)
    let p99 = r["image_to_pose_ms_p99"].as_f64().unwrap();
    assert!(
        p99 > 0.0 && p99 < 150.0,
        "image-to-pose p99 {p99} ms\n{r}\n{}",
        latency_tail(dir.path(), 150.0)
    );
    // Load did not collapse tracking. Not "never lost": the depth node is niced below the
    // tracker, and where other work shares its core (another tenant of the machine; in the
    // `integration` binary, the test libtest ran beside this one)
    // its depth can come seconds late, and a keyframe that old leaves the camera's view:
    // 0 lost on a quiet machine; CI once saw 46 of 341 frames lost with depth 1.9 s late
    // (p99). A collapse loses nearly every frame after some point.
    let lost = count("edam/tracker", "lost");
    let anchored_frames = count("edam/tracker", "ok") + count("edam/tracker", "degraded") + lost;
    assert!(
        anchored_frames > 0 && lost * 4 <= anchored_frames,
        "lost {lost} of {anchored_frames} frames tracked after anchoring\n{r}"
    );
    assert_eq!(count("edam/tracker", "resets"), 0, "{r}");
    // Every keyframe reached the map.
    // At least the anchor: how many more depth frames the niced depth node gets done on the
    // one core depends on what else runs there (47-52 keyframes on a quiet machine, 1 with
    // two compilers running beside it).
    let keyframes = count("edam/tracker", "keyframes");
    assert!(keyframes >= 1, "{r}");
    assert_eq!(count("edam/fusion", "keyframes_missed"), 0, "{r}");
    assert_eq!(
        count("edam/fusion", "keyframes_fused")
            + count("edam/fusion", "keyframes_reanchor_not_fused")
            + count("edam/tracker", "keyframes_unsent_no_subscriber"),
        keyframes,
        "{r}"
    );
    // Every image not skipped got a pose but those before the first keyframe, which the
    // tracker counts (`initialising`: how many depends on when the niced depth node gets the
    // core, 2-13 seen), the lost ones (no pose is published for a lost frame), and the last
    // few in flight at the stop.
    let initialising = count("edam/tracker", "initialising");
    assert!(
        r["poses"].as_u64().unwrap() + skipped + initialising + lost + 3 >= images,
        "{r}"
    );
}

/// Bursts of images at 3x the camera's rate on one CPU: the tracker sheds what it cannot
/// track (counted), nothing queues (poses stay fresh in the bursts and right after them), and
/// tracking goes on.
#[test]
fn image_bursts_are_shed_with_counts_not_queued() {
    if !netns::enter(
        module_path!(),
        "image_bursts_are_shed_with_counts_not_queued",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // 30 Hz, and 90 Hz for 1.5 s in every 3 s (bursts at 1.5-3, 4.5-6 and 7.5-9 s).
    let r = pipeline_on_one_cpu(
        dir.path(),
        &["--fps", "30", "--burst", "3,1.5,3", "--duration-s", "9"],
    );
    let count = |key: &str| status_count(&r, "edam/tracker", key);
    let images = r["images"].as_u64().unwrap();
    let burst_images = r["burst_images"].as_u64().unwrap();
    // About 135 + 405 images: the bursts are most of them.
    assert!(
        burst_images * 2 > images,
        "{burst_images} of {images} in bursts\n{r}"
    );
    // Shed, and counted: every image reached the tracker and is accounted for.
    assert!(count("images_skipped_overload") > 0, "nothing shed\n{r}");
    assert_eq!(count("images"), images, "{r}");
    assert_eq!(count("images_missed"), 0, "{r}");
    // Not queued: the poses published in a burst and between bursts are fresh (a queue
    // of a 1.5 s burst at 90 Hz would be hundreds of ms behind by its end).
    for key in [
        "image_to_pose_ms_p99_in_bursts",
        "image_to_pose_ms_p99_between_bursts",
    ] {
        let p99 = r[key].as_f64().unwrap_or(f64::NAN);
        assert!(
            p99 > 0.0 && p99 < 150.0,
            "{key} {p99} ms\n{r}\n{}",
            latency_tail(dir.path(), 150.0)
        );
    }
    // Tracking goes on (bars as in the overload test above, for the same reasons).
    let lost = count("lost");
    let anchored = count("ok") + count("degraded") + lost;
    assert!(
        anchored > 0 && lost * 4 <= anchored,
        "lost {lost} of {anchored}\n{r}"
    );
    assert_eq!(count("resets"), 0, "{r}");
    assert!(
        r["pose_ratio_in_bursts"].as_f64().unwrap_or(0.0) > 0.0,
        "{r}"
    );
}
