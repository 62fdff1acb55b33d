//! The bodies of the fuzz targets (`fuzz/fuzz_targets/*.rs`, run with `cargo fuzz`): one pure
//! function per parser that reads bytes from outside the process (DDS messages, service and
//! parameter requests, bag files, meshes, depth files, trajectories, map snapshots, parameter
//! files, intrinsics, images).
//!
//! They live in the library, not in the fuzz crate, so that the normal (stable) test suite
//! replays every committed corpus file and every crash regression through exactly the code
//! the fuzzer ran (`tests/integration/fuzz_corpus.rs`), and a fuzz target is one line.
//!
//! Each target takes arbitrary bytes and returns [`Outcome`]: `Ok` when the input was accepted
//! and processed as the program would, `Err` with the parser's error message when it was
//! refused. Neither is a failure; a panic, an abort (allocation failure) or a hang is. Where a
//! cheap exact property exists it is checked too (a PLY or CDR message that is accepted
//! re-encodes to bytes that decode to the same bytes again), and a violation panics, because a
//! parser that accepts bytes but misreads them is a bug as much as a crash is.
//!
//! Targets that need a file (the bag readers open paths) write the bytes to a file in a
//! per-thread folder under the system temporary folder and remove it afterwards. No target
//! opens a socket.

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::geometry::{PinholeCamera, Pose};
use crate::msgs::{self, cdr, convert};

/// What a target did with its input: `Ok` accepted, `Err(message)` refused with a typed error
/// (the message is the error's text).
pub type Outcome = Result<(), String>;

/// A fuzz target: its name (the folder under `fuzz/corpus/` and the file under
/// `fuzz/fuzz_targets/`) and its body.
#[derive(Debug, Clone, Copy)]
pub struct Target {
    /// The target's name.
    pub name: &'static str,
    /// The body.
    pub run: fn(&[u8]) -> Outcome,
}

/// Every fuzz target, in the order `tools/fuzz.sh` runs them.
pub const TARGETS: &[Target] = &[
    Target {
        name: "cdr",
        run: cdr_message,
    },
    Target {
        name: "bag_mcap",
        run: bag_mcap,
    },
    Target {
        name: "bag_sqlite",
        run: bag_sqlite,
    },
    Target {
        name: "bag_metadata",
        run: bag_metadata,
    },
    Target {
        name: "ply",
        run: ply,
    },
    Target {
        name: "npy",
        run: npy,
    },
    Target {
        name: "trajectory",
        run: trajectory,
    },
    Target {
        name: "map_snapshot",
        run: map_snapshot,
    },
    Target {
        name: "params_yaml",
        run: params_yaml,
    },
    Target {
        name: "intrinsics",
        run: intrinsics,
    },
    Target {
        name: "image",
        run: image,
    },
    Target {
        name: "dataset",
        run: dataset,
    },
];

/// The message types [`cdr_message`] decodes, by ROS name; the input's first byte picks one
/// (modulo the count), the rest is the serialized message with its encapsulation header.
/// Every type a node or tool subscribes to or serves, plus the rest of `msgs` (a bag may hold
/// any of them).
pub const CDR_TYPES: &[&str] = &[
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/CameraInfo",
    "edam_msgs/msg/PseudoRgbd",
    "edam_msgs/msg/Keyframe",
    "edam_msgs/msg/KeyframePoses",
    "edam_msgs/msg/MeshChunk",
    "rosgraph_msgs/msg/Clock",
    "std_msgs/msg/Header",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/TransformStamped",
    "nav_msgs/msg/Path",
    "tf2_msgs/msg/TFMessage",
    "visualization_msgs/msg/Marker",
    "diagnostic_msgs/msg/DiagnosticArray",
    "edam_msgs/srv/SaveMap_Request",
    "edam_msgs/srv/SaveMap_Response",
    "edam_msgs/srv/ResetTracker_Request",
    "edam_msgs/srv/ResetTracker_Response",
    "rcl_interfaces/srv/ListParameters_Request",
    "rcl_interfaces/srv/GetParameters_Request",
    "rcl_interfaces/srv/GetParameterTypes_Request",
    "rcl_interfaces/srv/SetParameters_Request",
    "rcl_interfaces/srv/DescribeParameters_Request",
];

/// Decodes, checks that the value re-encodes to bytes that decode to the same bytes again,
/// and returns the value.
fn decode_checked<T: Serialize + DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, String> {
    let value: T = cdr::decode(bytes, what).map_err(|e| e.to_string())?;
    let once = cdr::encode(&value).map_err(|e| e.to_string())?;
    let again: T = match cdr::decode(&once, what) {
        Ok(v) => v,
        Err(e) => panic!("{what}: accepted, re-encoded, then refused: {e}"),
    };
    let twice = cdr::encode(&again).map_err(|e| e.to_string())?;
    assert!(
        once == twice,
        "{what}: re-encoding an accepted message is not stable"
    );
    Ok(value)
}

fn pose(p: &msgs::PoseMsg) -> Result<Pose, String> {
    Pose::try_from(p).map_err(|e| e.to_string())
}

/// Decodes `bytes` as the ROS type `type_name` and runs the conversions the node that
/// receives it runs (image layouts, camera, pose, pseudo-RGBD frame, parameter values).
/// Unknown type names are refused.
pub fn decode_as(type_name: &str, bytes: &[u8]) -> Outcome {
    let what = type_name;
    match type_name {
        "sensor_msgs/msg/Image" => {
            let img: msgs::Image = decode_checked(bytes, what)?;
            // The depth node and the tracker take colour, the depth node also depth; each
            // conversion refuses what does not fit, so all are tried.
            let colour = convert::check_colour_image(&img, "image")
                .and_then(|()| convert::rgb_from_image(&img, "image").map(drop));
            let depth = convert::depth_from_image(&img, "image").map(drop);
            colour.or(depth).map_err(|e| e.to_string())
        }
        "sensor_msgs/msg/CompressedImage" => {
            // What the nodes on `image_transport: compressed` run: the header check for a
            // skipped frame, the JPEG / PNG decoder for the one they take.
            let m: msgs::CompressedImage = decode_checked(bytes, what)?;
            let checked = crate::msgs::compressed::check_compressed(&m, "image");
            let decoded = crate::msgs::compressed::rgb_from_compressed(&m, "image");
            if let (Ok(size), Ok(img)) = (&checked, &decoded) {
                assert_eq!(*size, img.size(), "the header's size is the decoded size");
            }
            checked.and(decoded).map(drop).map_err(|e| e.to_string())
        }
        "sensor_msgs/msg/CameraInfo" => {
            let info: msgs::CameraInfo = decode_checked(bytes, what)?;
            let camera = convert::camera_from_info(&info).map_err(|e| e.to_string())?;
            check_camera(&camera);
            Ok(())
        }
        "edam_msgs/msg/PseudoRgbd" => {
            let m: msgs::PseudoRgbd = decode_checked(bytes, what)?;
            convert::RgbdFrame::try_from(&m)
                .map(drop)
                .map_err(|e| e.to_string())
        }
        "edam_msgs/msg/Keyframe" => {
            let kf: msgs::Keyframe = decode_checked(bytes, what)?;
            convert::RgbdFrame::try_from(&kf.frame).map_err(|e| e.to_string())?;
            pose(&kf.pose).map(drop)
        }
        "edam_msgs/msg/KeyframePoses" => {
            let m: msgs::KeyframePoses = decode_checked(bytes, what)?;
            m.poses.iter().try_for_each(|p| pose(&p.pose).map(drop))
        }
        "edam_msgs/msg/MeshChunk" => decode_checked::<msgs::MeshChunk>(bytes, what).map(drop),
        "rosgraph_msgs/msg/Clock" => {
            let c: msgs::Clock = decode_checked(bytes, what)?;
            let s = convert::seconds_from_time(&c.clock);
            assert!(
                s.is_finite(),
                "a ROS time is always a finite number of seconds"
            );
            Ok(())
        }
        "std_msgs/msg/Header" => decode_checked::<msgs::Header>(bytes, what).map(drop),
        "geometry_msgs/msg/PoseStamped" => {
            let m: msgs::PoseStamped = decode_checked(bytes, what)?;
            pose(&m.pose).map(drop)
        }
        "geometry_msgs/msg/TransformStamped" => {
            decode_checked::<msgs::TransformStamped>(bytes, what).map(drop)
        }
        "nav_msgs/msg/Path" => {
            let m: msgs::Path = decode_checked(bytes, what)?;
            m.poses.iter().try_for_each(|p| pose(&p.pose).map(drop))
        }
        "tf2_msgs/msg/TFMessage" => decode_checked::<msgs::TfMessage>(bytes, what).map(drop),
        "visualization_msgs/msg/Marker" => decode_checked::<msgs::Marker>(bytes, what).map(drop),
        "diagnostic_msgs/msg/DiagnosticArray" => {
            decode_checked::<msgs::DiagnosticArray>(bytes, what).map(drop)
        }
        "edam_msgs/srv/SaveMap_Request" => {
            decode_checked::<msgs::SaveMapRequest>(bytes, what).map(drop)
        }
        "edam_msgs/srv/SaveMap_Response" => {
            decode_checked::<msgs::SaveMapResponse>(bytes, what).map(drop)
        }
        "edam_msgs/srv/ResetTracker_Request" => {
            decode_checked::<msgs::ResetTrackerRequest>(bytes, what).map(drop)
        }
        "edam_msgs/srv/ResetTracker_Response" => {
            decode_checked::<msgs::ResetTrackerResponse>(bytes, what).map(drop)
        }
        "rcl_interfaces/srv/ListParameters_Request" => {
            decode_checked::<ros2_client::rcl_interfaces::ListParametersRequest>(bytes, what)
                .map(drop)
        }
        "rcl_interfaces/srv/GetParameters_Request" => {
            decode_checked::<ros2_client::rcl_interfaces::GetParametersRequest>(bytes, what)
                .map(drop)
        }
        "rcl_interfaces/srv/GetParameterTypes_Request" => {
            decode_checked::<ros2_client::rcl_interfaces::GetParameterTypesRequest>(bytes, what)
                .map(drop)
        }
        "rcl_interfaces/srv/SetParameters_Request" => {
            let m: ros2_client::rcl_interfaces::SetParametersRequest = decode_checked(bytes, what)?;
            // What the node's parameter service does with each: convert to a typed value
            // and compare it with the declared one.
            for p in m.parameter {
                let value = ros2_client::ParameterValue::from(p.value);
                let _ = crate::ros::param_client::format_value(&value);
            }
            Ok(())
        }
        "rcl_interfaces/srv/DescribeParameters_Request" => {
            decode_checked::<ros2_client::rcl_interfaces::DescribeParametersRequest>(bytes, what)
                .map(drop)
        }
        other => Err(format!("no decoder for the type '{other}'")),
    }
}

/// Projects and back-projects a few points with an accepted camera, as tracking does first.
/// No finiteness is asserted: the camera checks accept any finite focal length > 0, and a
/// focal length of 1e-300 px makes infinite rays without being a parser bug.
fn check_camera(camera: &PinholeCamera) {
    let (w, h) = (camera.width as f64, camera.height as f64);
    for (u, v) in [(camera.cx, camera.cy), (0.0, 0.0), (w, h)] {
        let p = camera.unproject(u, v, 1.0);
        let _ = camera.project(&p);
    }
}

/// CDR decoding of every message and service request type ([`CDR_TYPES`]; the first byte
/// picks the type) and the conversions the receiving node runs.
pub fn cdr_message(data: &[u8]) -> Outcome {
    let Some((&selector, bytes)) = data.split_first() else {
        return Err("empty input".into());
    };
    decode_as(CDR_TYPES[selector as usize % CDR_TYPES.len()], bytes)
}

/// A folder of this process and thread under the system temporary folder (threads of one test
/// binary run targets at the same time).
fn scratch_dir() -> PathBuf {
    let thread = format!("{:?}", std::thread::current().id());
    let thread: String = thread.chars().filter(char::is_ascii_digit).collect();
    std::env::temp_dir().join(format!("edam-fuzz-{}-{thread}", std::process::id()))
}

/// Writes `bytes` to `name` in the scratch folder, runs `f` on its path and removes it.
fn with_file(name: &str, bytes: &[u8], f: impl FnOnce(&Path) -> Outcome) -> Outcome {
    let dir = scratch_dir();
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let path = dir.join(name);
    std::fs::write(&path, bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let outcome = f(&path);
    let _ = std::fs::remove_dir_all(&dir);
    outcome
}

/// Most messages a bag target reads, so that a large valid bag cannot make one run slow.
const BAG_MESSAGE_LIMIT: usize = 4096;

/// Opens a bag file, lists its topics and reads every message (up to a limit), decoding each
/// as its topic's type when edam knows it, as `edam replay` does.
fn bag_file(path: &Path) -> Outcome {
    let mut reader = crate::io::bag::BagReader::open(path).map_err(|e| e.to_string())?;
    let types: std::collections::HashMap<String, String> = reader
        .topics()
        .iter()
        .map(|t| (t.name.clone(), t.type_name.clone()))
        .collect();
    let messages = reader.messages(None).map_err(|e| e.to_string())?;
    for m in messages.take(BAG_MESSAGE_LIMIT) {
        let m = m.map_err(|e| e.to_string())?;
        if let Some(t) = types.get(&m.topic)
            && CDR_TYPES.contains(&t.as_str())
        {
            // A message that does not decode is a refused message, not a refused bag.
            let _ = decode_as(t, &m.data);
        }
    }
    Ok(())
}

/// The MCAP bag reader (summary, chunk indexes, chunks, linear scan) on one `.mcap` file.
pub fn bag_mcap(data: &[u8]) -> Outcome {
    with_file("fuzz.mcap", data, bag_file)
}

/// The sqlite3 bag reader on one `.db3` file.
pub fn bag_sqlite(data: &[u8]) -> Outcome {
    with_file("fuzz.db3", data, bag_file)
}

/// rosbag2's `metadata.yaml`, in a folder holding an (empty) `bag_0.mcap` and `bag_0.db3` so
/// that file lists can resolve.
pub fn bag_metadata(data: &[u8]) -> Outcome {
    let text = std::str::from_utf8(data).map_err(|e| e.to_string())?;
    with_file("bag_0.mcap", b"", |mcap| {
        let dir = mcap.parent().unwrap_or(Path::new("."));
        std::fs::write(dir.join("bag_0.db3"), b"").map_err(|e| e.to_string())?;
        crate::io::bag::metadata::parse(text, &dir.join("metadata.yaml"), dir)
            .map(drop)
            .map_err(|e| e.to_string())
    })
}

/// The PLY reader (ASCII and binary little endian). An accepted mesh written back as binary
/// PLY must read back to the same bytes.
pub fn ply(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz.ply");
    let mesh = crate::io::ply::parse_ply(data, path).map_err(|e| e.to_string())?;
    let bytes = crate::io::ply::ply_bytes(&mesh);
    let back = crate::io::ply::parse_ply(&bytes, path)
        .unwrap_or_else(|e| panic!("an accepted mesh, written back, is refused: {e}"));
    assert!(
        crate::io::ply::ply_bytes(&back) == bytes,
        "an accepted mesh does not survive a write and a read"
    );
    Ok(())
}

/// The `.npy` depth reader.
pub fn npy(data: &[u8]) -> Outcome {
    crate::io::npy::parse_npy_f32(data, Path::new("fuzz.npy"))
        .map(drop)
        .map_err(|e| e.to_string())
}

/// TUM and KITTI trajectory text (both parsers on the same text; accepted when either is).
pub fn trajectory(data: &[u8]) -> Outcome {
    let text = std::str::from_utf8(data).map_err(|e| e.to_string())?;
    let path = Path::new("fuzz.txt");
    let tum = crate::io::trajectory::parse_tum(text, path);
    let kitti = crate::io::trajectory::parse_kitti(text, path);
    for poses in [&tum, &kitti].into_iter().flatten() {
        for p in poses {
            let q = p.world_from_camera.rotation;
            assert!(
                (q.norm() - 1.0).abs() < 1e-6,
                "an accepted pose has a non-unit rotation {q:?}"
            );
        }
    }
    match (tum, kitti) {
        (Err(a), Err(b)) => Err(format!("{a}; {b}")),
        _ => Ok(()),
    }
}

/// The map loaders: the fusion node's snapshot (`EDAMSNAP` header) and the bare volume
/// (`EDAMTSDF`, `edam fuse --load-map`). The first byte chooses how much of the framing the
/// target repairs, so the fuzzer also reaches the checks behind the length and checksum:
/// 0 nothing, 1 the checksum, 2 the block count and the checksum; bit 2 parses the rest as
/// a snapshot instead of a bare volume.
pub fn map_snapshot(data: &[u8]) -> Outcome {
    use crate::fusion::serialize::MAGIC;
    let Some((&mode, rest)) = data.split_first() else {
        return Err("empty input".into());
    };
    let snapshot = mode & 4 != 0;
    // The snapshot header that precedes the volume (see `fusion::snapshot`).
    const SNAP_HEAD: usize = 8 + 4 + 1 + 4 + 8 + 1 + 4;
    let (head, volume) = if snapshot {
        rest.split_at(rest.len().min(SNAP_HEAD))
    } else {
        (&[][..], rest)
    };
    let mut volume = volume.to_vec();
    // Offsets in the volume's header (see `fusion::serialize`).
    const COUNT_AT: usize = 8 + 4 + 8 * 4 + 4 + 1 + 8 + 8 + 8;
    const HEADER: usize = COUNT_AT + 8;
    const BLOCK: usize = 3 * 4 + 8 + crate::fusion::VOXELS_PER_BLOCK * (4 + 4 + 3);
    if mode & 3 == 2 && volume.len() >= HEADER + 8 && volume.starts_with(MAGIC) {
        let count = ((volume.len() - HEADER - 8) / BLOCK) as u64;
        volume.truncate(HEADER + count as usize * BLOCK + 8);
        volume[COUNT_AT..HEADER].copy_from_slice(&count.to_le_bytes());
    }
    if mode & 3 != 0 && volume.len() >= 8 {
        let body = volume.len() - 8;
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for &b in &volume[..body] {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        volume[body..].copy_from_slice(&h.to_le_bytes());
    }
    if snapshot {
        let bytes = [head, &volume].concat();
        crate::fusion::snapshot::parse_snapshot(&bytes, false)
            .map(drop)
            .map_err(|e| e.to_string())
    } else {
        let v = crate::fusion::TsdfVolume::from_bytes(&volume, false).map_err(|e| e.to_string())?;
        // A loaded map is meshed: the fusion node and `edam fuse` do that next.
        let _ = v.block_count();
        Ok(())
    }
}

/// The params YAML: parsed, each node's configuration merged and validated as `edam launch`
/// does, its parameters declared, and every `*_s` period or timeout turned into a duration as
/// the nodes do.
pub fn params_yaml(data: &[u8]) -> Outcome {
    use crate::ros::params::{ParamsFile, declared_parameters};
    use crate::ros::{depth_node::DepthNodeConfig, fusion_node::FusionNodeConfig};
    use crate::ros::{runtime::duration_s, tracker_node::TrackerNodeConfig};
    let text = std::str::from_utf8(data).map_err(|e| e.to_string())?;
    let file = ParamsFile::parse(text, "fuzz.yaml").map_err(|e| e.to_string())?;
    for node in file.nodes().map(str::to_string).collect::<Vec<_>>() {
        let _ = file.use_sim_time(&node);
    }
    let durations = |declared: Vec<(String, ros2_client::ParameterValue)>| {
        for (name, value) in declared {
            if let ros2_client::ParameterValue::Double(s) = value
                && name.ends_with("_s")
            {
                let _ = duration_s(s);
            }
        }
    };
    let depth: DepthNodeConfig = file.config_for("depth").map_err(|e| e.to_string())?;
    depth.validate().map_err(|e| e.to_string())?;
    durations(declared_parameters(&depth));
    let tracker: TrackerNodeConfig = file.config_for("tracker").map_err(|e| e.to_string())?;
    tracker.validate().map_err(|e| e.to_string())?;
    durations(declared_parameters(&tracker));
    let fusion: FusionNodeConfig = file.config_for("fusion").map_err(|e| e.to_string())?;
    fusion.validate().map_err(|e| e.to_string())?;
    durations(declared_parameters(&fusion));
    Ok(())
}

/// `intrinsics.txt`: the first four bytes are the image width and height (`u16` each, as the
/// dataset reader takes them from the first image), the rest the file's text.
pub fn intrinsics(data: &[u8]) -> Outcome {
    let Some((size, text)) = data.split_first_chunk::<4>() else {
        return Err("shorter than the image size".into());
    };
    let w = u16::from_le_bytes([size[0], size[1]]) as u32;
    let h = u16::from_le_bytes([size[2], size[3]]) as u32;
    let text = std::str::from_utf8(text).map_err(|e| e.to_string())?;
    let camera = PinholeCamera::from_intrinsics_text(text, w, h).map_err(|e| e.to_string())?;
    check_camera(&camera);
    Ok(())
}

/// Image decoding as the dataset readers do it: the first byte picks colour (PNG or JPEG, as
/// `image01/*.jpg` or `rgb/*.png`) or a 16-bit depth PNG; the rest is the file.
pub fn image(data: &[u8]) -> Outcome {
    use crate::io::png::{decode_depth_png, decode_rgb};
    let Some((&kind, bytes)) = data.split_first() else {
        return Err("empty input".into());
    };
    let result = match kind % 3 {
        0 => decode_rgb(bytes, Path::new("fuzz.jpg")).map(drop),
        1 => decode_rgb(bytes, Path::new("fuzz.png")).map(drop),
        _ => decode_depth_png(bytes, Path::new("fuzz.png"), 1000.0).map(drop),
    };
    result.map_err(|e| e.to_string())
}

/// The text files a [`dataset`] input may write into its folder.
pub const DATASET_FILES: &[&str] = &[
    "rgb.txt",
    "depth.txt",
    "associations.txt",
    "right.txt",
    "groundtruth.txt",
    "depth_scale.txt",
    "intrinsics.txt",
];

/// A 4x3 colour PNG and a 4x3 16-bit depth PNG, encoded once.
fn fixture_pngs() -> &'static (Vec<u8>, Vec<u8>) {
    static PNGS: std::sync::OnceLock<(Vec<u8>, Vec<u8>)> = std::sync::OnceLock::new();
    PNGS.get_or_init(|| {
        let encode = |img: ::image::DynamicImage| {
            let mut out = std::io::Cursor::new(Vec::new());
            // Encoding a 4x3 image in memory cannot fail; an empty file would only make the
            // target refuse every input, which the corpus replay test notices.
            let _ = img.write_to(&mut out, ::image::ImageFormat::Png);
            out.into_inner()
        };
        let rgb =
            ::image::RgbImage::from_fn(4, 3, |x, y| ::image::Rgb([x as u8 * 60, y as u8 * 80, 7]));
        let depth = ::image::ImageBuffer::<::image::Luma<u16>, Vec<u16>>::from_fn(4, 3, |x, y| {
            ::image::Luma([50 + (x + 4 * y) as u16])
        });
        (
            encode(::image::DynamicImage::ImageRgb8(rgb)),
            encode(::image::DynamicImage::ImageLuma16(depth)),
        )
    })
}

/// A dataset folder opened and read as `edam track` / `edam replay` do (layout detection, list
/// files, associations, ground truth, depth scale, intrinsics, then every frame decoded). The
/// input is text: sections `#= <name>` followed by the file's content, for the names in
/// [`DATASET_FILES`]; a section `#= hamlyn` makes a Hamlyn layout instead. The folder always
/// holds 4x3 images `rgb/0.png`, `rgb/1.png`, `depth/0.png` (and `image01/`, `depth01/`
/// for Hamlyn), so the lists have files to name.
pub fn dataset(data: &[u8]) -> Outcome {
    let text = std::str::from_utf8(data).map_err(|e| e.to_string())?;
    with_file("input.txt", data, |input| {
        let dir = input.parent().unwrap_or(Path::new("."));
        let (rgb_png, depth_png) = fixture_pngs();
        let io = |e: std::io::Error| e.to_string();
        let mut hamlyn = false;
        for section in text.split("#= ").skip(1) {
            let (name, content) = section.split_once('\n').unwrap_or((section, ""));
            let name = name.trim();
            if name == "hamlyn" {
                hamlyn = true;
            } else if DATASET_FILES.contains(&name) {
                std::fs::write(dir.join(name), content).map_err(io)?;
            }
        }
        let (colour, depth) = if hamlyn {
            ("image01", "depth01")
        } else {
            ("rgb", "depth")
        };
        std::fs::create_dir_all(dir.join(colour)).map_err(io)?;
        std::fs::create_dir_all(dir.join(depth)).map_err(io)?;
        for name in ["0.png", "1.png"] {
            std::fs::write(dir.join(colour).join(name), rgb_png).map_err(io)?;
        }
        std::fs::write(dir.join(depth).join("0.png"), depth_png).map_err(io)?;
        let options = crate::io::dataset::DatasetOptions::default();
        let sequence =
            crate::io::dataset::open_dataset(dir, &options).map_err(|e| e.to_string())?;
        for i in 0..sequence.len().min(4) {
            sequence.load(i).map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}
