//! What viewers open: the rviz2 config in `config/edam.rviz` against the graph's topics and
//! QoS, and edam's MCAP files read the way Foxglove reads them (the `mcap` Python reader with
//! `mcap-ros2-support`, tools/mcap_check.py). No DDS.

// Helpers outside #[test] functions unwrap too: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use edam::io::bag::BagWriter;
use edam::ros::topics::{self, QosKind};
use serde_json::Value;

use crate::kit::{self, run, text};

/// (reliable, transient local) of the writer of a graph topic.
fn writer_qos(kind: QosKind) -> (bool, bool) {
    match kind {
        QosKind::Sensor | QosKind::Pose | QosKind::Clock => (false, false),
        QosKind::Latched | QosKind::MapChunk => (true, true),
        QosKind::Depth
        | QosKind::Tf
        | QosKind::Keyframe
        | QosKind::KeyframePoses
        | QosKind::Status
        | QosKind::Request
        | QosKind::SensorReliable => (true, false),
    }
}

#[test]
fn rviz_config_shows_the_graphs_topics_with_qos_that_matches() {
    let path = kit::repo_root().join("config/edam.rviz");
    let text = std::fs::read_to_string(&path).unwrap();
    let v: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
    let vm = &v["Visualization Manager"];
    assert_eq!(vm["Global Options"]["Fixed Frame"].as_str(), Some("map"));
    let displays = vm["Displays"].as_sequence().unwrap();
    let class_of = |topic: &str| {
        displays
            .iter()
            .find(|d| d["Topic"]["Value"].as_str() == Some(topic))
            .map(|d| d["Class"].as_str().unwrap_or_default().to_string())
    };
    assert_eq!(
        class_of("/edam/mesh_marker").as_deref(),
        Some("rviz_default_plugins/Marker")
    );
    assert_eq!(
        class_of("/edam/path").as_deref(),
        Some("rviz_default_plugins/Path")
    );
    assert_eq!(
        class_of("/edam/depth_image").as_deref(),
        Some("rviz_default_plugins/Image")
    );
    assert!(
        displays
            .iter()
            .any(|d| d["Class"].as_str() == Some("rviz_default_plugins/TF"))
    );
    // A reader that asks for more than the writer offers (reliable from a best-effort writer,
    // transient local from a volatile one) silently never matches: check every display.
    let mut checked = 0;
    for d in displays {
        let Some(topic) = d["Topic"]["Value"].as_str() else {
            continue;
        };
        let spec = topics::ALL
            .iter()
            .find(|t| t.name == topic)
            .unwrap_or_else(|| panic!("{topic}: not a topic of the edam graph"));
        let (w_reliable, w_transient) = writer_qos(spec.qos);
        let r_reliable = d["Topic"]["Reliability Policy"].as_str() == Some("Reliable");
        let r_transient = d["Topic"]["Durability Policy"].as_str() == Some("Transient Local");
        assert!(
            (!r_reliable || w_reliable) && (!r_transient || w_transient),
            "{topic}: rviz asks reliable={r_reliable} transient_local={r_transient}, the \
             writer offers reliable={w_reliable} transient_local={w_transient}"
        );
        // A latched topic is worth asking for as latched: a late rviz gets the map at once.
        if w_transient {
            assert!(r_reliable && r_transient, "{topic}: ask for it latched");
        }
        checked += 1;
    }
    assert_eq!(checked, 3);
}

/// The project venv's Python with the Foxglove `mcap` reader; under CI its absence fails.
pub fn mcap_python() -> Option<PathBuf> {
    let py = kit::repo_root().join(".venv/bin/python");
    let ok = py.exists()
        && std::process::Command::new(&py)
            .args(["-c", "import mcap, mcap_ros2"])
            .status()
            .is_ok_and(|s| s.success());
    if ok {
        return Some(py);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must have mcap and mcap-ros2-support in {} (tools/setup.sh full)",
        py.display()
    );
    eprintln!(
        "SKIPPED: no mcap / mcap-ros2-support in {} (tools/setup.sh full)",
        py.display()
    );
    None
}

/// tools/mcap_check.py's summary of one MCAP file.
pub fn mcap_check(py: &Path, file: &Path) -> Value {
    let out = run(std::process::Command::new(py)
        .arg(kit::repo_root().join("tools/mcap_check.py"))
        .arg(file));
    assert!(out.status.success(), "{}", text(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The `.mcap` file of a bag folder.
pub fn mcap_file(bag: &Path) -> PathBuf {
    std::fs::read_dir(bag)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .unwrap_or_else(|| panic!("no .mcap in {}", bag.display()))
}

/// What Foxglove needs of every channel: CDR messages, a `ros2msg` schema named
/// `pkg/msg/Type` holding the whole definition (each dependency once, after a line of 80 `=`
/// and `MSG: pkg/msg/Type`, as rosbag2 writes it), and messages that decode with it.
pub fn assert_foxglove_reads(summary: &Value) {
    assert_eq!(summary["profile"], "ros2", "{summary}");
    assert_eq!(summary["has_summary"], true);
    assert_eq!(summary["has_statistics"], true);
    assert!(summary["chunk_indexes"].as_u64().unwrap() > 0, "{summary}");
    assert!(
        summary["message_indexes"].as_u64().unwrap() > 0,
        "{summary}"
    );
    assert!(
        summary["metadata"]
            .as_array()
            .unwrap()
            .iter()
            .any(|m| m == "rosbag2"),
        "{summary}"
    );
    for (topic, c) in summary["channels"].as_object().unwrap() {
        assert_eq!(c["message_encoding"], "cdr", "{topic}");
        assert_eq!(c["schema_encoding"], "ros2msg", "{topic}");
        let ty = c["schema_name"].as_str().unwrap();
        let want = edam::msgs::cdr::message_definition(ty)
            .unwrap_or_else(|| panic!("{topic}: edam has no definition of {ty}"));
        let sections: Vec<&str> = want
            .lines()
            .filter_map(|l| l.strip_prefix("MSG: "))
            .collect();
        assert_eq!(
            c["schema_sections"].as_array().unwrap().len(),
            sections.len(),
            "{topic}: {c}"
        );
        assert_eq!(
            c["schema_separators"].as_u64().unwrap() as usize,
            sections.len(),
            "{topic}"
        );
        assert_eq!(c["decoded"], c["count"], "{topic}: {c}");
    }
}

#[test]
fn every_message_type_in_an_edam_mcap_decodes_as_foxglove_reads_it() {
    let text = std::fs::read_to_string(kit::repo_root().join("tests/data/cdr/samples.json"))
        .expect("samples.json");
    let samples: serde_json::Map<String, Value> = serde_json::from_str(&text).expect("json");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("every");
    let mut w = BagWriter::create(&dir).unwrap();
    let mut written = Vec::new();
    for (i, (ty, sample)) in samples.iter().enumerate() {
        if ty.starts_with('_') || ty.contains("/srv/") {
            continue;
        }
        let parts: Vec<&str> = ty.split('/').collect();
        let golden = kit::repo_root()
            .join("tests/data/cdr")
            .join(format!("{}__{}.cdr", parts[0], parts[2]));
        let topic = format!("/sample/{}", ty.replace("/msg/", "/"));
        w.add_topic(&topic, ty, "").unwrap();
        w.write(
            &topic,
            1_700_000_000_000_000_000 + i as u64,
            &std::fs::read(golden).unwrap(),
        )
        .unwrap();
        written.push((topic, ty.clone(), sample.clone()));
    }
    assert!(written.len() >= 15);
    w.finish().unwrap();
    let Some(py) = mcap_python() else { return };
    let summary = mcap_check(&py, &mcap_file(&dir));
    assert_foxglove_reads(&summary);
    let channels = summary["channels"].as_object().unwrap();
    assert_eq!(channels.len(), written.len());
    for (topic, ty, sample) in &written {
        let c = &channels[topic.as_str()];
        assert_eq!(c["schema_name"].as_str(), Some(ty.as_str()));
        assert_eq!(c["decoded"], 1, "{topic}");
        // Spot checks of the decoded values against the sample.
        if let Some(frame) = sample["header"]["frame_id"].as_str() {
            assert_eq!(
                c["first"]["header.frame_id"].as_str(),
                Some(frame),
                "{topic}"
            );
        }
    }
    let img = &channels["/sample/sensor_msgs/CompressedImage"]["first"];
    assert_eq!(
        img["format"],
        samples["sensor_msgs/msg/CompressedImage"]["format"]
    );
}
