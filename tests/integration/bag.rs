//! rosbag2 and CDR against an independent implementation (the PyPI `rosbags` package):
//! golden CDR bytes for every wire type (no Python needed), bags edam writes read by rosbags,
//! bags rosbags writes (sqlite3 and MCAP) read by edam, multi-file bags, and bad input.

use super::kit::repo_root;
use edam::io::IoError;
use edam::io::bag::{BagMessage, BagReader, BagWriter};
use edam::msgs::cdr;
use edam::msgs::*;
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;
use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::process::Command;

// ---------------------------------------------------------------------------------------------
// Golden CDR

fn golden_file(type_name: &str) -> PathBuf {
    let parts: Vec<&str> = type_name.split('/').collect();
    let name = if parts[1] == "msg" {
        format!("{}__{}.cdr", parts[0], parts[2])
    } else {
        format!("{}__{}__{}.cdr", parts[0], parts[1], parts[2])
    };
    repo_root().join("tests/data/cdr").join(name)
}

fn check_golden<T>(type_name: &str, sample: &Value)
where
    T: Serialize + DeserializeOwned + PartialEq + Debug,
{
    let msg: T = serde_json::from_value(sample.clone())
        .unwrap_or_else(|e| panic!("{type_name}: sample does not fit the Rust struct: {e}"));
    let path = golden_file(type_name);
    let golden = std::fs::read(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run .venv/bin/python tools/make_cdr_golden.py",
            path.display()
        )
    });
    let ours = cdr::encode(&msg).expect("test data");
    if ours != golden {
        let at = ours
            .iter()
            .zip(&golden)
            .position(|(a, b)| a != b)
            .unwrap_or(ours.len().min(golden.len()));
        panic!(
            "{type_name}: our CDR differs from rosbags' at byte {at} (ours {} bytes, rosbags {}):\n\
             ours    {:02x?}\nrosbags {:02x?}",
            ours.len(),
            golden.len(),
            &ours[at.saturating_sub(4)..(at + 12).min(ours.len())],
            &golden[at.saturating_sub(4)..(at + 12).min(golden.len())],
        );
    }
    let back: T = cdr::decode(&golden, type_name).expect("test data");
    assert_eq!(back, msg, "{type_name}: decoding rosbags' bytes");
}

#[test]
fn cdr_golden_bytes_match_rosbags_for_every_type() {
    let text = std::fs::read_to_string(repo_root().join("tests/data/cdr/samples.json")).unwrap();
    let samples: serde_json::Map<String, Value> = serde_json::from_str(&text).unwrap();
    let mut checked = Vec::new();
    for (name, sample) in &samples {
        if name.starts_with('_') {
            continue;
        }
        match name.as_str() {
            "std_msgs/msg/Header" => check_golden::<Header>(name, sample),
            "sensor_msgs/msg/Image" => check_golden::<Image>(name, sample),
            "sensor_msgs/msg/CompressedImage" => check_golden::<CompressedImage>(name, sample),
            "sensor_msgs/msg/CameraInfo" => check_golden::<CameraInfo>(name, sample),
            "geometry_msgs/msg/PoseStamped" => check_golden::<PoseStamped>(name, sample),
            "geometry_msgs/msg/TransformStamped" => check_golden::<TransformStamped>(name, sample),
            "nav_msgs/msg/Path" => check_golden::<edam::msgs::Path>(name, sample),
            "tf2_msgs/msg/TFMessage" => check_golden::<TfMessage>(name, sample),
            "visualization_msgs/msg/Marker" => check_golden::<Marker>(name, sample),
            "diagnostic_msgs/msg/DiagnosticArray" => check_golden::<DiagnosticArray>(name, sample),
            "rosgraph_msgs/msg/Clock" => check_golden::<Clock>(name, sample),
            "edam_msgs/msg/PseudoRgbd" => check_golden::<PseudoRgbd>(name, sample),
            "edam_msgs/msg/Keyframe" => check_golden::<Keyframe>(name, sample),
            "edam_msgs/msg/MeshChunk" => check_golden::<MeshChunk>(name, sample),
            "edam_msgs/msg/KeyframePoses" => check_golden::<KeyframePoses>(name, sample),
            "edam_msgs/srv/SaveMap_Request" => check_golden::<SaveMapRequest>(name, sample),
            "edam_msgs/srv/SaveMap_Response" => check_golden::<SaveMapResponse>(name, sample),
            "edam_msgs/srv/ResetTracker_Request" => {
                check_golden::<ResetTrackerRequest>(name, sample)
            }
            "edam_msgs/srv/ResetTracker_Response" => {
                check_golden::<ResetTrackerResponse>(name, sample)
            }
            other => panic!("samples.json has {other}, which this test does not map to a struct"),
        }
        checked.push(name.clone());
    }
    // Every top-level wire type of src/msgs/ (the nested ones are inside these).
    for required in [
        "std_msgs/msg/Header",
        "sensor_msgs/msg/Image",
        "sensor_msgs/msg/CompressedImage",
        "sensor_msgs/msg/CameraInfo",
        "geometry_msgs/msg/PoseStamped",
        "geometry_msgs/msg/TransformStamped",
        "nav_msgs/msg/Path",
        "tf2_msgs/msg/TFMessage",
        "visualization_msgs/msg/Marker",
        "diagnostic_msgs/msg/DiagnosticArray",
        "rosgraph_msgs/msg/Clock",
        "edam_msgs/msg/PseudoRgbd",
        "edam_msgs/msg/Keyframe",
        "edam_msgs/msg/MeshChunk",
        "edam_msgs/msg/KeyframePoses",
        "edam_msgs/srv/SaveMap_Request",
        "edam_msgs/srv/SaveMap_Response",
        "edam_msgs/srv/ResetTracker_Request",
        "edam_msgs/srv/ResetTracker_Response",
    ] {
        assert!(
            checked.iter().any(|c| c == required),
            "no sample for {required}"
        );
    }
    // No stale golden file without a sample.
    for entry in std::fs::read_dir(repo_root().join("tests/data/cdr")).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().to_string();
        if let Some(stem) = name.strip_suffix(".cdr") {
            assert!(
                checked.iter().any(|c| golden_file(c).ends_with(&name)),
                "golden file {stem}.cdr has no sample"
            );
        }
    }
}

#[test]
fn cdr_definitions_are_the_reference_copies() {
    // src/msgs/definitions/ (compiled in) and tests/data/ros_msgs/ (what the field-order test
    // reads) must not drift apart.
    let reference = repo_root().join("tests/data/ros_msgs");
    let mut n = 0;
    for pkg in std::fs::read_dir(&reference).expect("ros_msgs") {
        let pkg = pkg.expect("entry").path();
        if !pkg.is_dir() {
            continue;
        }
        for file in std::fs::read_dir(&pkg).expect("pkg") {
            let file = file.expect("entry").path();
            let ty = format!(
                "{}/msg/{}",
                pkg.file_name().expect("name").to_string_lossy(),
                file.file_stem().expect("stem").to_string_lossy()
            );
            let text = std::fs::read_to_string(&file).expect("msg");
            let def =
                cdr::message_definition(&ty).unwrap_or_else(|| panic!("no definition of {ty}"));
            assert!(
                def.starts_with(&text),
                "{ty}: the compiled-in definition differs from {}",
                file.display()
            );
            n += 1;
        }
    }
    assert!(n >= 20, "only {n} reference definitions");
}

// ---------------------------------------------------------------------------------------------
// Helpers

/// The project venv's Python when it has rosbags, else None with the reason printed.
fn python() -> Option<PathBuf> {
    let py = repo_root().join(".venv/bin/python");
    if !py.exists() {
        eprintln!(
            "skipping the rosbags cross-check: {} does not exist (tools/setup.sh creates it)",
            py.display()
        );
        return None;
    }
    let ok = Command::new(&py)
        .args(["-c", "import rosbags"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("skipping the rosbags cross-check: rosbags is not installed in .venv");
        return None;
    }
    Some(py)
}

fn bag_check(py: &Path, verb: &str, path: &Path) -> Value {
    let out = Command::new(py)
        .arg(repo_root().join("tools/bag_check.py"))
        .arg(verb)
        .arg(path)
        .output()
        .expect("test data");
    assert!(
        out.status.success(),
        "bag_check.py {verb} {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("test data")
}

const T0_NS: u64 = 1_700_000_000_000_000_000;

const LATCHED_QOS: &str = "- history: 1
  depth: 1
  reliability: 1
  durability: 1
  deadline:
    sec: 0
    nsec: 0
  lifespan:
    sec: 0
    nsec: 0
  liveliness: 1
  liveliness_lease_duration:
    sec: 0
    nsec: 0
  avoid_ros_namespace_conventions: false";

/// The messages edam writes in the tests, kept typed to compare with what readers decode.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // a few test messages
enum Sent {
    Image(Image),
    Pose(PoseStamped),
    Info(CameraInfo),
}

impl Sent {
    fn encode(&self) -> Vec<u8> {
        match self {
            Sent::Image(m) => cdr::encode(m),
            Sent::Pose(m) => cdr::encode(m),
            Sent::Info(m) => cdr::encode(m),
        }
        .expect("test data")
    }

    /// Asserts that `json` (a reader's decoded message, as bag_check.py prints it) is this
    /// message.
    fn assert_json(&self, json: &Value, what: &str) {
        let ours = match self {
            Sent::Image(m) => serde_json::to_value(m),
            Sent::Pose(m) => serde_json::to_value(m),
            Sent::Info(m) => serde_json::to_value(m),
        }
        .expect("test data");
        assert_eq!(json, &summarize(ours), "{what}");
    }

    /// Asserts that CDR `bytes` decode to this message.
    fn assert_cdr(&self, bytes: &[u8], what: &str) {
        match self {
            Sent::Image(m) => assert_eq!(
                &cdr::decode::<Image>(bytes, what).expect("test data"),
                m,
                "{what}"
            ),
            Sent::Pose(m) => assert_eq!(
                &cdr::decode::<PoseStamped>(bytes, what).expect("test data"),
                m,
                "{what}"
            ),
            Sent::Info(m) => assert_eq!(
                &cdr::decode::<CameraInfo>(bytes, what).expect("test data"),
                m,
                "{what}"
            ),
        }
    }
}

/// bag_check.py's form of a message: byte arrays over 256 bytes as `{len, crc32}`.
fn summarize(v: Value) -> Value {
    match v {
        Value::Array(items)
            if items.len() > 256 && items.iter().all(|x| x.as_u64().is_some_and(|b| b < 256)) =>
        {
            let bytes: Vec<u8> = items
                .iter()
                .map(|x| x.as_u64().expect("test data") as u8)
                .collect();
            serde_json::json!({"len": bytes.len(), "crc32": crc32(&bytes)})
        }
        Value::Array(items) => Value::Array(items.into_iter().map(summarize).collect()),
        Value::Object(map) => {
            Value::Object(map.into_iter().map(|(k, v)| (k, summarize(v))).collect())
        }
        other => other,
    }
}

/// CRC-32 (IEEE, as zlib.crc32).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn stamp(t_ns: u64) -> Time {
    Time {
        sec: (t_ns / 1_000_000_000) as i32,
        nanosec: (t_ns % 1_000_000_000) as u32,
    }
}

/// (topic, log time, message): `n` images of `width`x`height` and one pose after each, plus a
/// latched CameraInfo, with times offset by `offset_ns`.
fn sample_stream(n: usize, width: u32, height: u32, offset_ns: u64) -> Vec<(String, u64, Sent)> {
    let mut out = Vec::new();
    let info = CameraInfo {
        header: Header {
            stamp: stamp(T0_NS + offset_ns),
            frame_id: "endoscope_optical".into(),
        },
        height,
        width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [200.0, 0.0, 160.0, 0.0, 200.0, 128.0, 0.0, 0.0, 1.0],
        ..Default::default()
    };
    out.push((
        "/endoscope/camera_info".to_string(),
        T0_NS + offset_ns,
        Sent::Info(info),
    ));
    for i in 0..n {
        let t = T0_NS + offset_ns + i as u64 * 33_333_333;
        let data: Vec<u8> = (0..(width * height * 3) as usize)
            .map(|k| ((k * 31 + i * 17) % 251) as u8)
            .collect();
        let image = Image {
            header: Header {
                stamp: stamp(t),
                frame_id: "endoscope_optical".into(),
            },
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: width * 3,
            data,
        };
        out.push(("/endoscope/image_raw".to_string(), t, Sent::Image(image)));
        let pose = PoseStamped {
            header: Header {
                stamp: stamp(t),
                frame_id: "map".into(),
            },
            pose: PoseMsg {
                position: Point {
                    x: 0.001 * i as f64,
                    y: -0.002,
                    z: 0.05 + 0.0001 * i as f64,
                },
                orientation: Quaternion::default(),
            },
        };
        out.push(("/edam/pose".to_string(), t + 2_000_000, Sent::Pose(pose)));
    }
    out
}

fn write_bag(dir: &Path, stream: &[(String, u64, Sent)]) -> PathBuf {
    let mut w = BagWriter::create(dir).expect("test data");
    w.add_topic("/endoscope/image_raw", "sensor_msgs/msg/Image", "")
        .expect("test data");
    w.add_topic("/edam/pose", "geometry_msgs/msg/PoseStamped", "")
        .expect("test data");
    w.add_topic(
        "/endoscope/camera_info",
        "sensor_msgs/msg/CameraInfo",
        LATCHED_QOS,
    )
    .expect("test data");
    for (topic, t, msg) in stream {
        w.write(topic, *t, &msg.encode()).expect("test data");
    }
    assert_eq!(w.message_count(), stream.len() as u64);
    w.finish().expect("test data")
}

fn read_all(reader: &mut BagReader, topics: Option<&[String]>) -> Vec<BagMessage> {
    reader
        .messages(topics)
        .expect("test data")
        .collect::<Result<Vec<_>, _>>()
        .expect("messages read")
}

fn assert_time_ordered(messages: &[BagMessage], what: &str) {
    for pair in messages.windows(2) {
        assert!(
            pair[0].log_time_ns <= pair[1].log_time_ns,
            "{what}: {} at {} before {} at {}",
            pair[0].topic,
            pair[0].log_time_ns,
            pair[1].topic,
            pair[1].log_time_ns
        );
    }
}

/// Sorted by time then topic: ties between topics have no defined order.
fn by_time(mut v: Vec<(String, u64, Sent)>) -> Vec<(String, u64, Sent)> {
    v.sort_by(|a, b| (a.1, &a.0).cmp(&(b.1, &b.0)));
    v
}

fn sorted_messages(mut v: Vec<BagMessage>) -> Vec<BagMessage> {
    v.sort_by(|a, b| (a.log_time_ns, &a.topic).cmp(&(b.log_time_ns, &b.topic)));
    v
}

// ---------------------------------------------------------------------------------------------
// Bags edam writes

#[test]
fn bag_written_by_edam_reads_back_and_rosbags_reads_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run1");
    // 10 images of 320x256 (245 KB each) and 10 poses: several 1 MB MCAP chunks.
    let stream = sample_stream(10, 320, 256, 0);
    assert_eq!(stream.len(), 21);
    let out = write_bag(&dir, &stream);
    assert_eq!(out, dir);
    assert!(dir.join("metadata.yaml").is_file());
    let mcap_file = dir.join("run1_0.mcap");
    assert!(mcap_file.is_file());
    let size = std::fs::metadata(&mcap_file).unwrap().len();
    println!("MCAP file: {size} bytes for {} messages", stream.len());

    // The MCAP layout rosbag2_storage_mcap writes: profile ros2, ros2msg schemas holding the
    // complete definitions, cdr channels with their QoS, zstd chunks (several: 2.5 MB of
    // images in 1 MB chunks), statistics.
    let bytes = std::fs::read(&mcap_file).expect("mcap file");
    let header = mcap::read::LinearReader::new(&bytes)
        .expect("MCAP")
        .next()
        .expect("a first record")
        .expect("a valid first record");
    match header {
        mcap::records::Record::Header(h) => assert_eq!(h.profile, "ros2"),
        other => panic!("first record is {other:?}"),
    }
    let summary = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("a summary section");
    assert!(
        summary.chunk_indexes.len() >= 2,
        "{} chunks",
        summary.chunk_indexes.len()
    );
    assert!(
        summary
            .chunk_indexes
            .iter()
            .all(|c| c.compression == "zstd")
    );
    assert_eq!(
        summary.stats.as_ref().expect("statistics").message_count,
        21
    );
    for channel in summary.channels.values() {
        let schema = channel.schema.as_ref().expect("a schema");
        assert_eq!(channel.message_encoding, "cdr");
        assert_eq!(schema.encoding, "ros2msg");
        let want = cdr::message_definition(&schema.name).expect("known type");
        assert_eq!(&schema.data[..], want.as_bytes(), "{}", schema.name);
        assert!(channel.metadata.contains_key("offered_qos_profiles"));
    }
    assert!(summary.metadata_indexes.iter().any(|m| m.name == "rosbag2"));

    let expect = by_time(stream.clone());
    for path in [&dir, &mcap_file] {
        let mut reader = BagReader::open(path).unwrap();
        let topics = reader.topics().to_vec();
        assert_eq!(topics.len(), 3, "{}", path.display());
        let find = |name: &str| topics.iter().find(|t| t.name == name).unwrap().clone();
        assert_eq!(find("/endoscope/image_raw").message_count, 10);
        assert_eq!(
            find("/endoscope/image_raw").type_name,
            "sensor_msgs/msg/Image"
        );
        assert_eq!(find("/edam/pose").message_count, 10);
        assert_eq!(
            find("/edam/pose").type_name,
            "geometry_msgs/msg/PoseStamped"
        );
        assert_eq!(
            find("/endoscope/camera_info").offered_qos_profiles,
            LATCHED_QOS
        );
        assert_eq!(reader.start_time_ns(), Some(T0_NS));
        assert_eq!(
            reader.end_time_ns(),
            Some(T0_NS + 9 * 33_333_333 + 2_000_000)
        );

        let got = read_all(&mut reader, None);
        assert_eq!(got.len(), stream.len());
        assert_time_ordered(&got, &path.display().to_string());
        for (m, (topic, t, sent)) in sorted_messages(got).iter().zip(&expect) {
            assert_eq!((&m.topic, m.log_time_ns), (topic, *t));
            assert_eq!(m.data, sent.encode(), "{topic} at {t}: bytes changed");
            sent.assert_cdr(&m.data, topic);
        }

        // A topic selection streams only those topics, still in order.
        let poses = read_all(&mut reader, Some(&["/edam/pose".to_string()]));
        assert_eq!(poses.len(), 10);
        assert!(poses.iter().all(|m| m.topic == "/edam/pose"));
        assert_time_ordered(&poses, "poses");
        let e = reader
            .messages(Some(&["/nope".to_string()]))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("/nope") && e.contains("/edam/pose"), "{e}");
    }

    // The same bag through rosbags: AnyReader builds its types from our MCAP schemas, the
    // plain Reader uses rosbags' own Jazzy definitions; bag_check.py requires both to agree.
    let Some(py) = python() else { return };
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926, "the CRC-32 check value");
    let summary = bag_check(&py, "read", &dir);
    assert_eq!(summary["message_count"], stream.len());
    assert_eq!(summary["topics"]["/endoscope/image_raw"]["count"], 10);
    assert_eq!(summary["topics"]["/edam/pose"]["count"], 10);
    assert_eq!(
        summary["topics"]["/endoscope/camera_info"]["type"],
        "sensor_msgs/msg/CameraInfo"
    );
    // Our QoS text parses in rosbags as one profile.
    assert_eq!(
        summary["topics"]["/endoscope/camera_info"]["qos_profiles"],
        1
    );
    assert_eq!(summary["start_time_ns"], T0_NS);
    assert_eq!(summary["end_time_ns"], T0_NS + 9 * 33_333_333 + 2_000_000);
    let mut decoded: Vec<&Value> = summary["messages"].as_array().unwrap().iter().collect();
    decoded.sort_by_key(|m| {
        (
            m["log_time_ns"].as_u64().unwrap(),
            m["topic"].as_str().unwrap().to_string(),
        )
    });
    assert_eq!(decoded.len(), expect.len());
    for (m, (topic, t, sent)) in decoded.iter().zip(&expect) {
        assert_eq!(m["topic"], topic.as_str());
        assert_eq!(m["log_time_ns"], *t);
        sent.assert_json(&m["msg"], &format!("rosbags decoding {topic} at {t}"));
    }
    // One decoded field spelled out, so a failure reads plainly.
    let first_pose = decoded.iter().find(|m| m["topic"] == "/edam/pose").unwrap();
    assert_eq!(first_pose["msg"]["header"]["frame_id"], "map");
    assert_eq!(first_pose["msg"]["pose"]["position"]["z"], 0.05);
    // The single .mcap file on its own too (no metadata.yaml involved).
    let single = bag_check(&py, "read", &mcap_file);
    assert_eq!(single["message_count"], stream.len());
}

#[test]
fn bag_with_every_message_type_decodes_in_rosbags() {
    // One sample of every message type in one bag: rosbags' AnyReader decodes each with the
    // definitions edam wrote into the MCAP schemas, its plain Reader with rosbags' own Jazzy and
    // edam_msgs types, and both must give the sample back.
    let text = std::fs::read_to_string(repo_root().join("tests/data/cdr/samples.json"))
        .expect("samples.json");
    let samples: serde_json::Map<String, Value> = serde_json::from_str(&text).expect("json");
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("every");
    let mut w = BagWriter::create(&dir).expect("create");
    let mut written = Vec::new();
    for (i, (ty, sample)) in samples.iter().enumerate() {
        if ty.starts_with('_') || ty.contains("/srv/") {
            continue;
        }
        let topic = format!("/sample/{}", ty.replace("/msg/", "/"));
        w.add_topic(&topic, ty, "").expect("topic");
        let golden = std::fs::read(golden_file(ty)).expect("golden");
        w.write(&topic, T0_NS + i as u64, &golden).expect("write");
        written.push((topic, sample.clone()));
    }
    assert_eq!(written.len(), 15);
    w.finish().expect("finish");
    let Some(py) = python() else { return };
    let summary = bag_check(&py, "read", &dir);
    assert_eq!(summary["message_count"], written.len());
    for (topic, sample) in &written {
        let got = summary["messages"]
            .as_array()
            .expect("messages")
            .iter()
            .find(|m| m["topic"] == topic.as_str())
            .unwrap_or_else(|| panic!("{topic} missing"));
        let mut want = sample.clone();
        if let Some(obj) = want.as_object_mut() {
            obj.remove("_comment");
        }
        assert_eq!(got["msg"], want, "{topic}");
    }
}

/// An MCAP written by another tool: unchunked, or chunked without any summary section.
fn write_plain_mcap(path: &Path, options: mcap::WriteOptions, stream: &[(String, u64, Sent)]) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let mut w = options.profile("ros2").create(file).expect("writer");
    let mut channels = std::collections::HashMap::new();
    for (topic, ty) in [
        ("/endoscope/camera_info", "sensor_msgs/msg/CameraInfo"),
        ("/endoscope/image_raw", "sensor_msgs/msg/Image"),
        ("/edam/pose", "geometry_msgs/msg/PoseStamped"),
    ] {
        let def = cdr::message_definition(ty).expect("definition");
        let schema = w.add_schema(ty, "ros2msg", def.as_bytes()).expect("schema");
        let meta =
            std::collections::BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
        let id = w.add_channel(schema, topic, "cdr", &meta).expect("channel");
        channels.insert(topic, id);
    }
    for (i, (topic, t, msg)) in stream.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: channels[topic.as_str()],
            sequence: i as u32,
            log_time: *t,
            publish_time: *t,
        };
        w.write_to_known_channel(&header, &msg.encode())
            .expect("write");
    }
    w.finish().expect("finish");
}

#[test]
fn bag_mcap_without_index_is_read_linearly() {
    let tmp = tempfile::tempdir().expect("tmp");
    let stream = sample_stream(3, 8, 4, 0);
    let variants = [
        (
            "unchunked.mcap",
            mcap::WriteOptions::new().use_chunks(false),
        ),
        (
            "no_summary.mcap",
            mcap::WriteOptions::new()
                .emit_summary_records(false)
                .emit_summary_offsets(false)
                .emit_statistics(false)
                .emit_chunk_indexes(false)
                .emit_message_indexes(false)
                .emit_metadata_indexes(false)
                .emit_attachment_indexes(false)
                .repeat_channels(false)
                .repeat_schemas(false),
        ),
    ];
    for (name, options) in variants {
        let path = tmp.path().join(name);
        write_plain_mcap(&path, options, &stream);
        // Neither file has a chunk index, so the indexed reader would find no messages.
        let summary = mcap::Summary::read(&std::fs::read(&path).expect("read")).expect("mcap");
        assert!(summary.is_none_or(|s| s.chunk_indexes.is_empty()), "{name}");
        let mut reader = BagReader::open(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        let image = reader
            .topics()
            .iter()
            .find(|t| t.name == "/endoscope/image_raw")
            .expect("image topic")
            .clone();
        assert_eq!(image.message_count, 3, "{name}");
        assert_eq!(image.type_name, "sensor_msgs/msg/Image", "{name}");
        assert_eq!(reader.start_time_ns(), Some(T0_NS), "{name}");
        let got = read_all(&mut reader, None);
        assert_eq!(got.len(), stream.len(), "{name}");
        for (m, (topic, t, sent)) in got.iter().zip(&stream) {
            assert_eq!((&m.topic, m.log_time_ns), (topic, *t), "{name}");
            sent.assert_cdr(&m.data, topic);
        }
        let poses = read_all(&mut reader, Some(&["/edam/pose".to_string()]));
        assert_eq!(poses.len(), 3, "{name}");
    }
}

#[test]
fn bag_from_several_files_is_read_in_log_time_order() {
    let tmp = tempfile::tempdir().unwrap();
    // Two recordings whose times interleave (the second starts 10 ms after the first).
    let a = sample_stream(5, 8, 4, 0);
    let b = sample_stream(5, 8, 4, 10_000_000);
    write_bag(&tmp.path().join("a"), &a);
    write_bag(&tmp.path().join("b"), &b);
    let dir = tmp.path().join("both");
    std::fs::create_dir(&dir).unwrap();
    std::fs::rename(tmp.path().join("a/a_0.mcap"), dir.join("both_0.mcap")).unwrap();
    std::fs::rename(tmp.path().join("b/b_0.mcap"), dir.join("both_1.mcap")).unwrap();
    let last = T0_NS + 10_000_000 + 4 * 33_333_333 + 2_000_000;
    let metadata = format!(
        "rosbag2_bagfile_information:
  version: 5
  storage_identifier: mcap
  relative_file_paths:
    - both/both_0.mcap
    - both_1.mcap
  duration:
    nanoseconds: {}
  starting_time:
    nanoseconds_since_epoch: {T0_NS}
  message_count: 22
  topics_with_message_count:
    - topic_metadata:
        name: /endoscope/image_raw
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles: ''
      message_count: 10
    - topic_metadata:
        name: /edam/pose
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles: ''
      message_count: 10
    - topic_metadata:
        name: /endoscope/camera_info
        type: sensor_msgs/msg/CameraInfo
        serialization_format: cdr
        offered_qos_profiles: ''
      message_count: 2
  compression_format: ''
  compression_mode: ''
",
        last - T0_NS
    );
    std::fs::write(dir.join("metadata.yaml"), metadata).unwrap();
    let mut reader = BagReader::open(&dir).unwrap();
    assert_eq!(reader.start_time_ns(), Some(T0_NS));
    assert_eq!(reader.end_time_ns(), Some(last));
    assert_eq!(
        reader.topics().iter().map(|t| t.message_count).sum::<u64>(),
        22
    );
    let got = read_all(&mut reader, None);
    assert_eq!(got.len(), 22);
    assert_time_ordered(&got, "two files");
    // Interleaved: the second file's first image comes before the first file's second image.
    let images: Vec<u64> = got
        .iter()
        .filter(|m| m.topic == "/endoscope/image_raw")
        .map(|m| m.log_time_ns)
        .collect();
    assert_eq!(images[..3], [T0_NS, T0_NS + 10_000_000, T0_NS + 33_333_333]);
    let expect = by_time([a, b].concat());
    for (m, (topic, t, sent)) in sorted_messages(got).iter().zip(&expect) {
        assert_eq!((&m.topic, m.log_time_ns), (topic, *t));
        sent.assert_cdr(&m.data, topic);
    }
}

/// A `.db3` in rosbag2's sqlite schema (Jazzy's, or the pre-Foxy one without QoS), rows
/// inserted out of time order.
fn write_db3(path: &Path, stream: &[(String, u64, Sent)], with_qos: bool) {
    let db = rusqlite::Connection::open(path).expect("db");
    let qos_column = if with_qos {
        ", offered_qos_profiles TEXT NOT NULL, type_description_hash TEXT NOT NULL"
    } else {
        ""
    };
    db.execute_batch(&format!(
        "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
         CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
             serialization_format TEXT NOT NULL{qos_column});
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
             timestamp INTEGER NOT NULL, data BLOB NOT NULL);
         CREATE INDEX timestamp_idx ON messages (timestamp ASC);"
    ))
    .expect("schema");
    let topics = [
        (
            "/endoscope/camera_info",
            "sensor_msgs/msg/CameraInfo",
            LATCHED_QOS,
        ),
        ("/endoscope/image_raw", "sensor_msgs/msg/Image", ""),
        ("/edam/pose", "geometry_msgs/msg/PoseStamped", ""),
    ];
    for (i, (name, ty, qos)) in topics.iter().enumerate() {
        if with_qos {
            db.execute(
                "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', ?4, '')",
                rusqlite::params![i as i64 + 1, name, ty, qos],
            )
        } else {
            db.execute(
                "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr')",
                rusqlite::params![i as i64 + 1, name, ty],
            )
        }
        .expect("topic");
    }
    // Newest first, so only ORDER BY timestamp gives the log-time order.
    for (topic, t, msg) in stream.iter().rev() {
        let id = topics.iter().position(|x| x.0 == topic).expect("topic") as i64 + 1;
        db.execute(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
            rusqlite::params![id, *t as i64, msg.encode()],
        )
        .expect("message");
    }
}

#[test]
fn bag_sqlite3_files_are_read_in_log_time_order() {
    let tmp = tempfile::tempdir().expect("tmp");
    let stream = sample_stream(4, 8, 4, 0);
    for with_qos in [true, false] {
        let path = tmp.path().join(format!("bag_{with_qos}.db3"));
        write_db3(&path, &stream, with_qos);
        let mut reader = BagReader::open(&path).expect("open");
        let info = reader
            .topics()
            .iter()
            .find(|t| t.name == "/endoscope/camera_info")
            .expect("camera_info")
            .clone();
        assert_eq!(info.message_count, 1);
        assert_eq!(
            info.offered_qos_profiles,
            if with_qos { LATCHED_QOS } else { "" }
        );
        assert_eq!(reader.start_time_ns(), Some(T0_NS));
        assert_eq!(
            reader.end_time_ns(),
            Some(T0_NS + 3 * 33_333_333 + 2_000_000)
        );
        let got = read_all(&mut reader, None);
        assert_eq!(got.len(), stream.len());
        assert_time_ordered(&got, "db3");
        for (m, (topic, t, sent)) in sorted_messages(got).iter().zip(&by_time(stream.clone())) {
            assert_eq!((&m.topic, m.log_time_ns), (topic, *t));
            sent.assert_cdr(&m.data, topic);
        }
        let poses = read_all(&mut reader, Some(&["/edam/pose".to_string()]));
        assert_eq!(poses.len(), 4);
    }
    // A damaged database (half of it) is an error naming the file, when opened or when read.
    let whole = std::fs::read(tmp.path().join("bag_true.db3")).expect("db3");
    let cut = tmp.path().join("cut.db3");
    std::fs::write(&cut, &whole[..whole.len() / 2]).expect("write");
    let e = match BagReader::open(&cut) {
        Err(e) => e.to_string(),
        Ok(mut r) => match r.messages(None) {
            Err(e) => e.to_string(),
            Ok(mut it) => it
                .find_map(|m| m.err())
                .map(|e| e.to_string())
                .expect("a cut database must fail somewhere"),
        },
    };
    assert!(e.contains("cut.db3"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Bags rosbags writes

#[test]
fn bags_written_by_rosbags_are_read() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let written = bag_check(&py, "write", tmp.path());
    let expected = written["messages"].as_array().unwrap();
    assert_eq!(expected.len(), 13);
    let sqlite_dir = tmp.path().join("sqlite");
    let mcap_dir = tmp.path().join("mcap");
    let db3 = sqlite_dir.join(written["bags"]["sqlite"]["files"][0].as_str().unwrap());
    let mcap_file = mcap_dir.join(written["bags"]["mcap"]["files"][0].as_str().unwrap());
    assert_eq!(db3.extension().unwrap(), "db3");
    assert_eq!(mcap_file.extension().unwrap(), "mcap");
    for path in [&sqlite_dir, &mcap_dir, &db3, &mcap_file] {
        let what = path.display().to_string();
        let mut reader = BagReader::open(path).unwrap_or_else(|e| panic!("{e}"));
        let topics = reader.topics().to_vec();
        let find = |name: &str| {
            topics
                .iter()
                .find(|t| t.name == name)
                .unwrap_or_else(|| panic!("{what}: no topic {name}"))
                .clone()
        };
        assert_eq!(find("/endoscope/image_raw").message_count, 6, "{what}");
        assert_eq!(find("/edam/pose").message_count, 6, "{what}");
        let info = find("/endoscope/camera_info");
        assert_eq!(info.type_name, "sensor_msgs/msg/CameraInfo", "{what}");
        assert_eq!(info.message_count, 1, "{what}");
        // rosbags stores the latched profile (version 9: a YAML list; version 8 and the MCAP
        // channel: YAML text); either way edam hands it on as YAML text.
        let qos: serde_yaml::Value = serde_yaml::from_str(&info.offered_qos_profiles)
            .unwrap_or_else(|e| panic!("{what}: QoS is not YAML: {e}"));
        let durability = &qos[0]["durability"];
        assert!(
            durability.as_u64() == Some(1) || durability.as_str() == Some("transient_local"),
            "{what}: durability {durability:?}"
        );
        assert_eq!(reader.start_time_ns(), Some(T0_NS), "{what}");
        assert_eq!(
            reader.end_time_ns(),
            Some(T0_NS + 5 * 33_333_333 + 1000),
            "{what}"
        );

        let got = read_all(&mut reader, None);
        assert_eq!(got.len(), 13, "{what}");
        assert_time_ordered(&got, &what);
        for m in &got {
            let want = expected
                .iter()
                .find(|e| e["topic"] == m.topic.as_str() && e["log_time_ns"] == m.log_time_ns)
                .unwrap_or_else(|| panic!("{what}: unexpected {} at {}", m.topic, m.log_time_ns));
            let label = format!("{what} {} at {}", m.topic, m.log_time_ns);
            match want["type"].as_str().unwrap() {
                "sensor_msgs/msg/Image" => {
                    let ours: Image = cdr::decode(&m.data, &label).unwrap();
                    assert_eq!(
                        ours,
                        serde_json::from_value::<Image>(want["msg"].clone()).unwrap(),
                        "{label}"
                    );
                    assert_eq!(ours.data.len(), 36);
                }
                "geometry_msgs/msg/PoseStamped" => {
                    let ours: PoseStamped = cdr::decode(&m.data, &label).unwrap();
                    assert_eq!(
                        ours,
                        serde_json::from_value::<PoseStamped>(want["msg"].clone()).unwrap(),
                        "{label}"
                    );
                }
                "sensor_msgs/msg/CameraInfo" => {
                    let ours: CameraInfo = cdr::decode(&m.data, &label).unwrap();
                    assert_eq!(
                        ours,
                        serde_json::from_value::<CameraInfo>(want["msg"].clone()).unwrap(),
                        "{label}"
                    );
                }
                other => panic!("unexpected type {other}"),
            }
        }
        let images = read_all(&mut reader, Some(&["/endoscope/image_raw".to_string()]));
        assert_eq!(images.len(), 6, "{what}");
    }
}

// ---------------------------------------------------------------------------------------------
// Bad input

fn open_err(path: &Path) -> IoError {
    match BagReader::open(path) {
        Ok(_) => panic!("{} opened, but it is not a valid bag", path.display()),
        Err(e) => e,
    }
}

#[test]
fn bag_bad_input_gets_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = write_bag(&tmp.path().join("good"), &sample_stream(3, 8, 4, 0));
    let mcap_file = dir.join("good_0.mcap");
    let bytes = std::fs::read(&mcap_file).unwrap();

    // A truncated MCAP (an interrupted copy).
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = open_err(&cut);
    assert!(matches!(e, IoError::BagTruncated { .. }), "{e:?}");
    let text = e.to_string();
    assert!(
        text.contains("cut.mcap") && text.contains("truncated"),
        "{text}"
    );

    // A text file named .db3.
    let fake = tmp.path().join("notes.db3");
    std::fs::write(&fake, "these are not the messages you are looking for\n").unwrap();
    let e = open_err(&fake);
    assert!(matches!(e, IoError::NotABag { .. }), "{e:?}");
    let text = e.to_string();
    assert!(
        text.contains("notes.db3") && text.contains("not an SQLite database"),
        "{text}"
    );

    // An SQLite database that is not a bag.
    let other_db = tmp.path().join("other.db3");
    rusqlite::Connection::open(&other_db)
        .unwrap()
        .execute_batch("CREATE TABLE t (x INTEGER); INSERT INTO t VALUES (1);")
        .unwrap();
    let e = open_err(&other_db).to_string();
    assert!(e.contains("other.db3") && e.contains("'topics'"), "{e}");

    // A folder without metadata.yaml.
    let no_meta = tmp.path().join("no_meta");
    std::fs::create_dir(&no_meta).unwrap();
    std::fs::copy(&mcap_file, no_meta.join("x_0.mcap")).unwrap();
    let e = open_err(&no_meta).to_string();
    assert!(e.contains("no_meta") && e.contains("metadata.yaml"), "{e}");

    // metadata.yaml without a required field, and one listing a missing file.
    let yaml = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
    let broken = tmp.path().join("broken");
    std::fs::create_dir(&broken).unwrap();
    std::fs::copy(&mcap_file, broken.join("good_0.mcap")).unwrap();
    std::fs::write(
        broken.join("metadata.yaml"),
        yaml.replace("  message_count: 7\n", ""),
    )
    .unwrap();
    let e = open_err(&broken).to_string();
    assert!(
        e.contains("metadata.yaml") && e.contains("rosbag2_bagfile_information.message_count"),
        "{e}"
    );
    std::fs::write(
        broken.join("metadata.yaml"),
        yaml.replace("good_0.mcap", "gone_0.mcap"),
    )
    .unwrap();
    let e = open_err(&broken).to_string();
    assert!(e.contains("gone_0.mcap") && e.contains("missing"), "{e}");
    std::fs::write(
        broken.join("metadata.yaml"),
        yaml.replace("storage_identifier: mcap", "storage_identifier: tape"),
    )
    .unwrap();
    let e = open_err(&broken).to_string();
    assert!(
        e.contains("storage_identifier") && e.contains("tape"),
        "{e}"
    );

    // A path that does not exist.
    let e = open_err(&tmp.path().join("nothing_here")).to_string();
    assert!(e.contains("nothing_here"), "{e}");

    // Writing: undeclared topic, bytes that are not CDR, an existing folder, a conflicting type.
    let mut w = BagWriter::create(&tmp.path().join("out")).unwrap();
    w.add_topic("/a", "std_msgs/msg/Header", "").unwrap();
    let header = cdr::encode(&Header::default()).unwrap();
    let e = w.write("/b", 1, &header).unwrap_err().to_string();
    assert!(
        e.contains("'/b'") && e.contains("not declared") && e.contains("/a"),
        "{e}"
    );
    let e = w.write("/a", 1, b"{\"json\": 1}").unwrap_err().to_string();
    assert!(e.contains("not serialized CDR"), "{e}");
    let e = w
        .add_topic("/a", "sensor_msgs/msg/Image", "")
        .unwrap_err()
        .to_string();
    assert!(e.contains("already declared"), "{e}");
    let e = w.add_topic("/c", "Header", "").unwrap_err().to_string();
    assert!(e.contains("pkg/msg/Type"), "{e}");
    w.write("/a", 1, &header).unwrap();
    w.finish().unwrap();
    let e = BagWriter::create(&tmp.path().join("out")).err().unwrap();
    assert!(matches!(e, IoError::OutputExists { .. }), "{e:?}");
    let e = e.to_string();
    assert!(e.contains("out") && e.contains("not empty"), "{e}");
    // The finished bag is intact and holds the one message.
    let mut reader = BagReader::open(&tmp.path().join("out")).unwrap();
    assert_eq!(read_all(&mut reader, None).len(), 1);
    // An empty existing folder is fine (a recorder may be given a fresh mkdir).
    std::fs::create_dir(tmp.path().join("empty")).unwrap();
    BagWriter::create(&tmp.path().join("empty"))
        .unwrap()
        .finish()
        .unwrap();
    let empty = BagReader::open(&tmp.path().join("empty")).unwrap();
    assert_eq!((empty.start_time_ns(), empty.end_time_ns()), (None, None));
    // A writer dropped without finish still leaves a readable bag.
    {
        let mut w = BagWriter::create(&tmp.path().join("dropped")).unwrap();
        w.add_topic("/a", "std_msgs/msg/Header", "").unwrap();
        w.write("/a", 5, &header).unwrap();
    }
    let mut reader = BagReader::open(&tmp.path().join("dropped")).unwrap();
    assert_eq!(read_all(&mut reader, None)[0].log_time_ns, 5);

    // A damaged chunk (bytes overwritten in the middle, summary intact): the error comes
    // while reading and names the file.
    let mut damaged = bytes.clone();
    let chunk = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("a summary")
        .chunk_indexes[0]
        .clone();
    let start = chunk.compressed_data_offset().expect("offset") as usize;
    for b in &mut damaged[start + 8..start + 40] {
        *b ^= 0x5a;
    }
    let bad = tmp.path().join("damaged.mcap");
    std::fs::write(&bad, &damaged).expect("write");
    let mut reader = BagReader::open(&bad).expect("the summary is intact");
    let e = reader
        .messages(None)
        .expect("index")
        .find_map(|m| m.err())
        .expect("a damaged chunk must fail");
    assert!(e.to_string().contains("damaged.mcap"), "{e}");

    // A message of the wrong type in a bag: decoding says so and names the topic.
    let mut reader = BagReader::open(&dir).unwrap();
    let image = read_all(&mut reader, Some(&["/endoscope/image_raw".to_string()])).remove(0);
    let e = cdr::decode::<PoseStamped>(&image.data, &image.topic)
        .unwrap_err()
        .to_string();
    assert!(e.contains("/endoscope/image_raw"), "{e}");
}
