//! The fuzz targets' committed corpora and crash regressions, replayed on stable through the
//! same functions `cargo fuzz` runs (`edam::fuzzing`): this is how CI runs every fuzz target
//! briefly, without nightly. The long runs are `tools/fuzz.sh`.
//!
//! Layout: `fuzz/corpus/<target>/*` (seeds and the minimised corpus), `fuzz/regressions/<target>/*`
//! (inputs that crashed, hung or aborted a parser before its fix: each must now be refused
//! with an error). The seeds are synthetic, written by [`write_seed_corpus`] from edam's own
//! writers and the golden CDR files; nothing derived from a real dataset is committed.

use std::collections::BTreeSet;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use edam::fuzzing::{CDR_TYPES, TARGETS, Target};

use super::kit::repo_root;

fn fuzz_dir() -> PathBuf {
    repo_root().join("fuzz")
}

/// The files of `dir`, sorted (none when it does not exist).
fn files_in(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

/// Runs one input, turning a panic into an error that names the file.
fn replay(target: &Target, file: &Path) -> Result<edam::fuzzing::Outcome, String> {
    let bytes = std::fs::read(file).map_err(|e| format!("{}: {e}", file.display()))?;
    std::panic::catch_unwind(AssertUnwindSafe(|| (target.run)(&bytes))).map_err(|p| {
        let message = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        format!(
            "{}: target {} panicked: {message}",
            file.display(),
            target.name
        )
    })
}

#[test]
fn fuzz_every_target_has_a_fuzz_target_file_and_a_seeded_corpus() {
    let declared: BTreeSet<&str> = TARGETS.iter().map(|t| t.name).collect();
    assert_eq!(declared.len(), TARGETS.len(), "target names must be unique");
    let files: BTreeSet<String> = files_in(&fuzz_dir().join("fuzz_targets"))
        .iter()
        .filter_map(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    let declared_owned: BTreeSet<String> = declared.iter().map(|s| s.to_string()).collect();
    assert_eq!(
        files, declared_owned,
        "fuzz/fuzz_targets/*.rs and edam::fuzzing::TARGETS must list the same targets"
    );
    let manifest = std::fs::read_to_string(fuzz_dir().join("Cargo.toml")).expect("fuzz/Cargo.toml");
    for t in TARGETS {
        let source =
            std::fs::read_to_string(fuzz_dir().join(format!("fuzz_targets/{}.rs", t.name)))
                .expect("target source");
        assert!(
            source.contains("edam::fuzzing::"),
            "fuzz/fuzz_targets/{}.rs must call edam::fuzzing",
            t.name
        );
        assert!(
            manifest.contains(&format!("name = \"{}\"", t.name)),
            "fuzz/Cargo.toml has no [[bin]] for {}",
            t.name
        );
        let corpus = files_in(&fuzz_dir().join("corpus").join(t.name));
        assert!(
            corpus.iter().any(|p| p
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("seed-"))),
            "fuzz/corpus/{} has no seed files (run the ignored test write_seed_corpus)",
            t.name
        );
    }
}

/// Every committed corpus file runs without a panic, and each target accepts some of its
/// corpus (so the corpus reaches past the first check, and a change that refuses every valid
/// input is noticed here).
#[test]
fn fuzz_committed_corpus_replays_without_a_crash() {
    let mut failures = Vec::new();
    for t in TARGETS {
        let corpus = files_in(&fuzz_dir().join("corpus").join(t.name));
        let mut accepted = 0;
        for file in &corpus {
            match replay(t, file) {
                Ok(Ok(())) => accepted += 1,
                Ok(Err(message)) => assert!(!message.is_empty(), "{}: empty error", file.display()),
                Err(panic) => failures.push(panic),
            }
        }
        if accepted == 0 {
            failures.push(format!(
                "target {}: none of its {} corpus files is accepted",
                t.name,
                corpus.len()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Every input that once crashed a parser is now refused with an error (not a panic, an abort
/// or acceptance of nonsense).
#[test]
fn fuzz_crash_regressions_are_refused_with_an_error() {
    let mut failures = Vec::new();
    let mut count = 0;
    for t in TARGETS {
        for file in files_in(&fuzz_dir().join("regressions").join(t.name)) {
            count += 1;
            match replay(t, &file) {
                Ok(Err(message)) => assert!(!message.is_empty()),
                Ok(Ok(())) => failures.push(format!("{}: accepted", file.display())),
                Err(panic) => failures.push(panic),
            }
        }
    }
    let dirs: Vec<PathBuf> = std::fs::read_dir(fuzz_dir().join("regressions"))
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    for d in dirs {
        let name = d.file_name().map(|n| n.to_string_lossy().into_owned());
        assert!(
            TARGETS.iter().any(|t| Some(t.name.to_string()) == name),
            "{}: not a fuzz target's name",
            d.display()
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    // The suite would pass vacuously if the folder moved.
    assert!(
        count > 0,
        "no crash regressions found under fuzz/regressions"
    );
}

/// The golden CDR files' type names map onto [`CDR_TYPES`] (their seeds pick the right type),
/// and each decodes as its type.
#[test]
fn fuzz_golden_cdr_files_decode_through_the_cdr_target() {
    let mut seen = 0;
    for file in files_in(&repo_root().join("tests/data/cdr")) {
        let Some(type_name) = golden_type_name(&file) else {
            continue;
        };
        let bytes = std::fs::read(&file).expect("golden file");
        // The golden samples decode; a node may still refuse one in its conversion (the
        // CameraInfo sample has distortion), whose error names the field, not the type.
        if let Err(e) = edam::fuzzing::decode_as(&type_name, &bytes) {
            assert!(
                !e.starts_with(&type_name),
                "{}: not decoded: {e}",
                file.display()
            );
        }
        seen += 1;
    }
    assert!(seen >= 15, "only {seen} golden CDR files");
}

/// `tests/data/cdr/sensor_msgs__Image.cdr` -> `sensor_msgs/msg/Image`;
/// `edam_msgs__srv__SaveMap_Request.cdr` -> `edam_msgs/srv/SaveMap_Request`.
fn golden_type_name(file: &Path) -> Option<String> {
    if file.extension()? != "cdr" {
        return None;
    }
    let stem = file.file_stem()?.to_str()?;
    let parts: Vec<&str> = stem.split("__").collect();
    Some(match parts.as_slice() {
        [pkg, "srv", name] => format!("{pkg}/srv/{name}"),
        [pkg, name] => format!("{pkg}/msg/{name}"),
        _ => return None,
    })
}

/// Writes the seed corpus: `fuzz/corpus/<target>/seed-*`. Run by hand after a format change:
/// `cargo test --test integration fuzz_corpus::write_seed_corpus -- --ignored`.
#[test]
#[ignore = "writes into the source tree; run by hand"]
fn write_seed_corpus() {
    let seeds = seeds::all();
    for (target, name, bytes) in &seeds {
        assert!(TARGETS.iter().any(|t| t.name == *target), "{target}");
        let dir = fuzz_dir().join("corpus").join(target);
        std::fs::create_dir_all(&dir).expect("corpus folder");
        std::fs::write(dir.join(format!("seed-{name}")), bytes).expect("seed");
    }
    for t in TARGETS {
        assert!(
            seeds.iter().any(|(target, _, _)| *target == t.name),
            "no seed for {}",
            t.name
        );
    }
}

mod seeds {
    use super::*;
    use edam::fusion::{TsdfConfig, TsdfVolume};
    use edam::geometry::{PinholeCamera, Pose, TriangleMesh};
    use edam::image::Image;
    use edam::io::bag::BagWriter;
    use edam::io::trajectory::{TimedPose, format_kitti, format_tum};
    use edam::msgs::{self, cdr};
    use nalgebra::{Translation3, UnitQuaternion};

    type Seed = (&'static str, String, Vec<u8>);

    pub fn all() -> Vec<Seed> {
        let mut out = Vec::new();
        cdr_seeds(&mut out);
        bag_seeds(&mut out);
        file_seeds(&mut out);
        out
    }

    fn selector(type_name: &str) -> u8 {
        CDR_TYPES
            .iter()
            .position(|t| *t == type_name)
            .unwrap_or_else(|| panic!("{type_name} not in CDR_TYPES")) as u8
    }

    fn cdr_seed(out: &mut Vec<Seed>, type_name: &str, bytes: &[u8]) {
        let mut seed = vec![selector(type_name)];
        seed.extend_from_slice(bytes);
        out.push(("cdr", type_name.replace('/', "__"), seed));
    }

    fn header() -> msgs::Header {
        msgs::Header {
            stamp: msgs::Time {
                sec: 12,
                nanosec: 345,
            },
            frame_id: "camera".into(),
        }
    }

    fn small_images() -> (
        edam::image::Rgb8Image,
        edam::image::DepthImage,
        PinholeCamera,
    ) {
        let rgb = Image::from_vec(4, 3, (0..12).map(|i| [i as u8, 2 * i as u8, 255]).collect())
            .expect("rgb");
        let depth =
            Image::from_vec(4, 3, (0..12).map(|i| 0.05 + i as f32 * 1e-3).collect()).expect("d");
        let camera = PinholeCamera::new(3.0, 3.0, 1.5, 1.0, 4, 3).expect("camera");
        (rgb, depth, camera)
    }

    fn cdr_seeds(out: &mut Vec<Seed>) {
        for file in files_in(&repo_root().join("tests/data/cdr")) {
            if let Some(t) = golden_type_name(&file)
                && CDR_TYPES.contains(&t.as_str())
            {
                cdr_seed(out, &t, &std::fs::read(&file).expect("golden"));
            }
        }
        // Messages the golden files do not cover in a form the nodes accept: a colour and a
        // depth image, and a keyframe whose frame converts.
        use edam::msgs::convert::{camera_info, image_from_depth, image_from_rgb, pose_msg};
        let (rgb, depth, camera) = small_images();
        let h = header();
        let image = image_from_rgb(&rgb, &h);
        let mut seed = vec![selector("sensor_msgs/msg/Image")];
        seed.extend_from_slice(&cdr::encode(&image).expect("enc"));
        out.push(("cdr", "colour-image".into(), seed));
        let depth_img = image_from_depth(&depth, &h);
        let mut seed_name = "sensor_msgs/msg/Image";
        let bytes = cdr::encode(&depth_img).expect("enc");
        let mut seed = vec![selector(seed_name)];
        seed.extend_from_slice(&bytes);
        out.push(("cdr", "depth-image".into(), seed));
        let frame = msgs::PseudoRgbd {
            header: h.clone(),
            color: image,
            depth: depth_img,
            camera_info: camera_info(&camera, &h),
            inference_duration_s: 0.01,
        };
        let kf = msgs::Keyframe {
            header: h.clone(),
            keyframe_id: 3,
            map_epoch: 1,
            pose: pose_msg(&Pose::identity()),
            frame: frame.clone(),
            status: msgs::Keyframe::STATUS_OK,
        };
        seed_name = "edam_msgs/msg/Keyframe";
        let mut seed = vec![selector(seed_name)];
        seed.extend_from_slice(&cdr::encode(&kf).expect("enc"));
        out.push(("cdr", "keyframe-valid".into(), seed));
        let mut seed = vec![selector("sensor_msgs/msg/CameraInfo")];
        seed.extend_from_slice(&cdr::encode(&frame.camera_info).expect("enc"));
        out.push(("cdr", "camera-info-rectified".into(), seed));
        let mut seed = vec![selector("edam_msgs/msg/PseudoRgbd")];
        seed.extend_from_slice(&cdr::encode(&frame).expect("enc"));
        out.push(("cdr", "pseudo-rgbd-valid".into(), seed));
        // Parameter service requests, as `ros2 param` sends them.
        use ros2_client::rcl_interfaces as rcl;
        cdr_seed(
            out,
            "rcl_interfaces/srv/ListParameters_Request",
            &cdr::encode(&rcl::ListParametersRequest {
                prefixes: vec!["tsdf".into()],
                depth: 0,
            })
            .expect("enc"),
        );
        let names = vec!["tsdf.voxel_size_m".to_string(), "use_sim_time".into()];
        cdr_seed(
            out,
            "rcl_interfaces/srv/GetParameters_Request",
            &cdr::encode(&rcl::GetParametersRequest {
                names: names.clone(),
            })
            .expect("enc"),
        );
        cdr_seed(
            out,
            "rcl_interfaces/srv/GetParameterTypes_Request",
            &cdr::encode(&rcl::GetParameterTypesRequest {
                names: names.clone(),
            })
            .expect("enc"),
        );
        cdr_seed(
            out,
            "rcl_interfaces/srv/DescribeParameters_Request",
            &cdr::encode(&rcl::DescribeParametersRequest { names }).expect("enc"),
        );
        use ros2_client::ParameterValue as V;
        let parameter = [
            V::Double(0.004),
            V::Integer(7),
            V::Boolean(true),
            V::String("adaptive".into()),
            V::DoubleArray(vec![1.0, 2.5]),
            V::StringArray(vec!["a".into()]),
            V::ByteArray(vec![1, 2]),
        ]
        .into_iter()
        .enumerate()
        .map(|(i, v)| ros2_client::parameters::raw::Parameter {
            name: format!("p{i}"),
            value: v.into(),
        })
        .collect();
        cdr_seed(
            out,
            "rcl_interfaces/srv/SetParameters_Request",
            &cdr::encode(&rcl::SetParametersRequest { parameter }).expect("enc"),
        );
    }

    fn bag_seeds(out: &mut Vec<Seed>) {
        use edam::msgs::convert::{camera_info, image_from_rgb};
        let (rgb, _, camera) = small_images();
        let h = header();
        let stream: Vec<(&str, &str, Vec<u8>)> = vec![
            (
                "/endoscope/camera_info",
                "sensor_msgs/msg/CameraInfo",
                cdr::encode(&camera_info(&camera, &h)).expect("enc"),
            ),
            (
                "/endoscope/image_raw",
                "sensor_msgs/msg/Image",
                cdr::encode(&image_from_rgb(&rgb, &h)).expect("enc"),
            ),
            (
                "/clock",
                "rosgraph_msgs/msg/Clock",
                cdr::encode(&msgs::Clock { clock: h.stamp }).expect("enc"),
            ),
        ];
        let tmp = tempfile::tempdir().expect("tmp");
        // As edam records: chunked, indexed, with metadata.yaml.
        let bag = tmp.path().join("bag");
        let mut w = BagWriter::create(&bag).expect("bag");
        for (topic, ty, _) in &stream {
            w.add_topic(topic, ty, "").expect("topic");
        }
        for (i, (topic, _, data)) in stream.iter().enumerate() {
            w.write(topic, 1_000 + i as u64, data).expect("write");
        }
        let dir = w.finish().expect("finish");
        for file in files_in(&dir) {
            let bytes = std::fs::read(&file).expect("bag file");
            match file.extension().and_then(|e| e.to_str()) {
                Some("mcap") => out.push(("bag_mcap", "edam-recorded.mcap".into(), bytes)),
                Some("yaml") => {
                    // The target's folder holds bag_0.mcap.
                    let stem = file_stem_of_mcap(&dir);
                    let text = String::from_utf8(bytes)
                        .expect("yaml")
                        .replace(&stem, "bag_0");
                    out.push((
                        "bag_metadata",
                        "edam-recorded.yaml".into(),
                        text.clone().into_bytes(),
                    ));
                    let sqlite = text
                        .replace("mcap", "sqlite3")
                        .replace("bag_0.sqlite3", "bag_0.db3");
                    out.push(("bag_metadata", "sqlite3.yaml".into(), sqlite.into_bytes()));
                }
                _ => {}
            }
        }
        // As other tools write MCAP: unchunked (read linearly), and chunked uncompressed and
        // LZ4; without CRCs, so that the fuzzer's changes to records are not all stopped by
        // a checksum.
        let variants = [
            (
                "unchunked.mcap",
                mcap::WriteOptions::new().use_chunks(false),
            ),
            (
                "chunked-plain.mcap",
                mcap::WriteOptions::new().compression(None),
            ),
            (
                "chunked-lz4.mcap",
                mcap::WriteOptions::new().compression(Some(mcap::Compression::Lz4)),
            ),
        ];
        for (name, options) in variants {
            let path = tmp.path().join(name);
            let file = std::io::BufWriter::new(std::fs::File::create(&path).expect("create"));
            let mut w = options
                .calculate_chunk_crcs(false)
                .calculate_data_section_crc(false)
                .calculate_summary_section_crc(false)
                .profile("ros2")
                .create(file)
                .expect("writer");
            for (i, (topic, ty, data)) in stream.iter().enumerate() {
                let def = cdr::message_definition(ty).expect("definition");
                let schema = w.add_schema(ty, "ros2msg", def.as_bytes()).expect("schema");
                let id = w
                    .add_channel(schema, topic, "cdr", &Default::default())
                    .expect("channel");
                let header = mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: i as u32,
                    log_time: 5 + i as u64,
                    publish_time: 5 + i as u64,
                };
                w.write_to_known_channel(&header, data).expect("write");
            }
            w.finish().expect("finish");
            drop(w);
            out.push(("bag_mcap", name.into(), std::fs::read(&path).expect("read")));
        }
        // rosbag2's sqlite3 schema (Jazzy's).
        let db3 = tmp.path().join("bag.db3");
        {
            let db = rusqlite::Connection::open(&db3).expect("db");
            db.execute_batch(
                "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
                 CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                     serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL,
                     type_description_hash TEXT NOT NULL);
                 CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
                     timestamp INTEGER NOT NULL, data BLOB NOT NULL);
                 CREATE INDEX timestamp_idx ON messages (timestamp ASC);",
            )
            .expect("schema");
            for (i, (topic, ty, data)) in stream.iter().enumerate() {
                db.execute(
                    "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '', '')",
                    rusqlite::params![i as i64 + 1, topic, ty],
                )
                .expect("topic");
                db.execute(
                    "INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
                    rusqlite::params![i as i64 + 1, 100 - i as i64, data],
                )
                .expect("message");
            }
        }
        out.push((
            "bag_sqlite",
            "rosbag2.db3".into(),
            std::fs::read(&db3).expect("read"),
        ));
    }

    fn file_stem_of_mcap(dir: &Path) -> String {
        files_in(dir)
            .iter()
            .find(|p| p.extension().is_some_and(|e| e == "mcap"))
            .and_then(|p| p.file_stem())
            .map(|s| s.to_string_lossy().into_owned())
            .expect("an mcap file")
    }

    fn file_seeds(out: &mut Vec<Seed>) {
        // PLY, binary (as edam writes) and ASCII with doubles and a quad (as Open3D can).
        let mesh = TriangleMesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.5],
            ],
            normals: vec![[0.0, 0.0, 1.0]; 4],
            colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        out.push(("ply", "binary.ply".into(), edam::io::ply::ply_bytes(&mesh)));
        let ascii = "ply\nformat ascii 1.0\ncomment x\nelement vertex 4\nproperty double x\n\
                     property double y\nproperty double z\nproperty uchar red\nproperty uchar green\n\
                     property uchar blue\nelement face 1\nproperty list uchar int vertex_indices\n\
                     element edge 1\nproperty int a\nproperty int b\nend_header\n\
                     0 0 0 1 2 3\n1 0 0 1 2 3\n1 1 0 1 2 3\n0 1 0 1 2 3\n4 0 1 2 3\n0 1\n";
        out.push(("ply", "ascii.ply".into(), ascii.as_bytes().to_vec()));
        // npy, <f4 as edam writes and <f8 (1, h, w) as NumPy can.
        let tmp = tempfile::tempdir().expect("tmp");
        let (rgb, depth, camera) = small_images();
        let npy = tmp.path().join("d.npy");
        edam::io::npy::write_npy_f32(&npy, &depth).expect("npy");
        out.push(("npy", "f4.npy".into(), std::fs::read(&npy).expect("read")));
        let mut header =
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 2, 3), }".to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut f8 = b"\x93NUMPY\x01\x00".to_vec();
        f8.extend_from_slice(&(header.len() as u16).to_le_bytes());
        f8.extend_from_slice(header.as_bytes());
        for i in 0..6 {
            f8.extend_from_slice(&(0.1 * i as f64).to_le_bytes());
        }
        out.push(("npy", "f8.npy".into(), f8));
        // Trajectories.
        let poses: Vec<TimedPose> = (0..3)
            .map(|i| TimedPose {
                timestamp_s: i as f64 / 30.0,
                world_from_camera: Pose::from_parts(
                    Translation3::new(0.01 * i as f64, 0.0, -0.002),
                    UnitQuaternion::from_euler_angles(0.01 * i as f64, 0.02, 0.0),
                ),
            })
            .collect();
        out.push((
            "trajectory",
            "tum.txt".into(),
            format_tum(&poses).into_bytes(),
        ));
        out.push((
            "trajectory",
            "kitti.txt".into(),
            format_kitti(&poses).into_bytes(),
        ));
        // Map: a bare volume (mode 0: as stored) and a fusion-node snapshot (mode 4).
        let mut volume = TsdfVolume::new(TsdfConfig {
            voxel_size_m: 0.01,
            truncation_m: 0.03,
            parallel: false,
            ..TsdfConfig::default()
        })
        .expect("volume");
        volume
            .integrate(&camera, &Pose::identity(), &depth, Some(&rgb))
            .expect("integrate");
        let map = volume.to_bytes();
        assert!(
            map.len() < 64 * 1024,
            "keep the map seed small: {}",
            map.len()
        );
        out.push((
            "map_snapshot",
            "volume.bin".into(),
            [&[0u8][..], &map].concat(),
        ));
        let mut snap = vec![4u8];
        snap.extend_from_slice(b"EDAMSNAP");
        snap.extend_from_slice(&1u32.to_le_bytes());
        snap.push(1);
        snap.extend_from_slice(&2u32.to_le_bytes());
        snap.extend_from_slice(&5u64.to_le_bytes());
        snap.push(1);
        snap.extend_from_slice(&9u32.to_le_bytes());
        snap.extend_from_slice(&map);
        out.push(("map_snapshot", "snapshot.bin".into(), snap));
        // Params: the shipped file and a small one with dotted keys and the wildcard section.
        let shipped = std::fs::read(repo_root().join("config/edam.yaml")).expect("edam.yaml");
        out.push(("params_yaml", "edam.yaml".into(), shipped));
        let small = "/**:\n  ros__parameters:\n    use_sim_time: true\n    status_period_s: 0.5\n\
                     fusion:\n  ros__parameters:\n    tsdf.voxel_size_m: 0.004\n    snapshot_period_s: 2.0\n";
        out.push((
            "params_yaml",
            "small.yaml".into(),
            small.as_bytes().to_vec(),
        ));
        // Intrinsics: 4x3 images, then the test data's file.
        let text = std::fs::read(repo_root().join("tests/data/tiny_dataset/intrinsics.txt"))
            .expect("intrinsics");
        let mut seed = Vec::new();
        seed.extend_from_slice(&320u16.to_le_bytes());
        seed.extend_from_slice(&256u16.to_le_bytes());
        seed.extend_from_slice(&text);
        out.push(("intrinsics", "tiny.txt".into(), seed));
        let comma = "# fx 0 cx\n3.0, 0, 1.5\n0 3.0 1.0\n0 0 1\n";
        out.push((
            "intrinsics",
            "commas.txt".into(),
            [
                &4u16.to_le_bytes()[..],
                &3u16.to_le_bytes(),
                comma.as_bytes(),
            ]
            .concat(),
        ));
        // Dataset folders: TUM (lists, associations, ground truth, depth scale) and Hamlyn.
        let intrinsics = "3.0 0 1.5\n0 3.0 1.0\n0 0 1\n";
        let tum = format!(
            "#= rgb.txt\n# timestamp filename\n0.000 rgb/0.png\n0.033 rgb/1.png\n\
             #= depth.txt\n0.001 depth/0.png\n#= right.txt\n0.0 rgb/1.png\n\
             #= groundtruth.txt\n{}#= depth_scale.txt\n1000\n#= intrinsics.txt\n{intrinsics}",
            format_tum(&poses)
        );
        out.push(("dataset", "tum.txt".into(), tum.into_bytes()));
        let assoc = format!(
            "#= rgb.txt\n0.0 rgb/0.png\n#= associations.txt\n0.0 rgb/0.png 0.0 depth/0.png\n\
             #= intrinsics.txt\n{intrinsics}"
        );
        out.push(("dataset", "tum-associations.txt".into(), assoc.into_bytes()));
        let hamlyn = format!("#= hamlyn\n#= intrinsics.txt\n{intrinsics}");
        out.push(("dataset", "hamlyn.txt".into(), hamlyn.into_bytes()));
        // Images: a JPEG (as Hamlyn's image01/), the test data's colour and 16-bit depth PNGs,
        // and an RGB PNG as edam writes it.
        let mut jpg = Vec::new();
        let raw: Vec<u8> = rgb.data().iter().flatten().copied().collect();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 80)
            .encode(
                &raw,
                rgb.width(),
                rgb.height(),
                image::ExtendedColorType::Rgb8,
            )
            .expect("jpeg");
        out.push(("image", "colour.jpg".into(), [&[0u8][..], &jpg].concat()));
        let tiny = repo_root().join("tests/data/tiny_dataset");
        if let Some(png) = files_in(&tiny.join("image01")).first() {
            let bytes = std::fs::read(png).expect("png");
            out.push((
                "image",
                "tiny-colour.png".into(),
                [&[1u8][..], &bytes].concat(),
            ));
        }
        if let Some(png) = files_in(&tiny.join("depth01")).first() {
            let bytes = std::fs::read(png).expect("png");
            out.push(("image", "depth.png".into(), [&[2u8][..], &bytes].concat()));
        }
        let png = tmp.path().join("c.png");
        edam::io::png::write_rgb_png(&png, &rgb).expect("png");
        let bytes = std::fs::read(&png).expect("png");
        out.push(("image", "colour.png".into(), [&[1u8][..], &bytes].concat()));
    }
}

/// Issue 16's fuzzing found: an MCAP chunk index entry whose compressed size points past the
/// end of the file made the reader allocate that size (`memory allocation of
/// 4611686018427387904 bytes failed`, an abort). It is now an error naming the file (the
/// reader's record length limit, and behind it edam's own check against the file's length).
#[test]
fn fuzz_regression_mcap_chunk_index_past_the_file_is_an_error() {
    let file = fuzz_dir().join("regressions/bag_mcap/chunk-index-compressed-size-past-the-file");
    let bytes = std::fs::read(&file).expect("regression input");
    let err = edam::fuzzing::bag_mcap(&bytes).expect_err("refused");
    assert!(
        err.contains("fuzz.mcap")
            && (err.contains("exceeds limit") || err.contains("past the end")),
        "{err}"
    );
}

/// Issue 16's fuzzing found: in an MCAP file without a chunk index (read linearly) a record
/// declaring 7.5e17 bytes made the reader grow its buffer to that (ASan: allocation-size-too-big;
/// without ASan an abort). The linear reader now has a record length limit.
#[test]
fn fuzz_regression_mcap_linear_record_longer_than_any_message_is_an_error() {
    let file = fuzz_dir().join("regressions/bag_mcap/linear-scan-record-length-7e17");
    let bytes = std::fs::read(&file).expect("regression input");
    let err = edam::fuzzing::bag_mcap(&bytes).expect_err("refused");
    assert!(err.contains("fuzz.mcap"), "{err}");
}
