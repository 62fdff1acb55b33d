//! The Rust wire structs (`src/msgs/`) mirror their `.msg` definitions field for field: same
//! names, same order (CDR has no field names, so order is the wire format), same kinds, fixed
//! array lengths, and nested messages recursively.

use super::kit::repo_root;
use edam::msgs::*;
use serde::Serialize;
use serde_json::Value;
use std::path::PathBuf;

fn msg_path(full: &str) -> PathBuf {
    let (pkg, name) = full.split_once('/').expect("pkg/Name");
    if pkg == "edam_msgs" {
        repo_root().join("msgs/msg").join(format!("{name}.msg"))
    } else {
        repo_root()
            .join("tests/data/ros_msgs")
            .join(pkg)
            .join(format!("{name}.msg"))
    }
}

/// (type, name) of each field, skipping comments, constants and default values.
fn parse_fields(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(|l| l.split('#').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty() && !l.contains('='))
        .map(|l| {
            let mut it = l.split_whitespace();
            let ty = it.next().expect("type").to_string();
            let name = it.next().expect("name").to_string();
            (ty, name)
        })
        .collect()
}

fn check_value(pkg: &str, ty: &str, value: &Value, path: &str) {
    let (base, array) = match ty.find('[') {
        Some(i) => (&ty[..i], Some(&ty[i..])),
        None => (ty, None),
    };
    if let Some(dims) = array {
        let arr = value
            .as_array()
            .unwrap_or_else(|| panic!("{path}: {ty} must be an array, got {value}"));
        let n = &dims[1..dims.len() - 1];
        if !n.is_empty() {
            let n: usize = n.trim_start_matches("<=").parse().expect("array length");
            assert_eq!(arr.len(), n, "{path}: {ty} must have {n} elements");
        }
        return;
    }
    match base {
        "string" => assert!(
            value.is_string(),
            "{path}: {ty} must be a string, got {value}"
        ),
        "bool" => assert!(
            value.is_boolean(),
            "{path}: {ty} must be a bool, got {value}"
        ),
        "byte" | "char" | "int8" | "uint8" | "int16" | "uint16" | "int32" | "uint32" | "int64"
        | "uint64" | "float32" | "float64" => {
            assert!(
                value.is_number(),
                "{path}: {ty} must be a number, got {value}"
            )
        }
        nested => {
            let full = if nested.contains('/') {
                nested.to_string()
            } else {
                format!("{pkg}/{nested}")
            };
            check_object(&full, value, path);
        }
    }
}

fn check_object(full: &str, value: &Value, path: &str) {
    let text = std::fs::read_to_string(msg_path(full)).unwrap_or_else(|e| panic!("{full}: {e}"));
    check_fields(full, &parse_fields(&text), value, path);
}

fn check_fields(full: &str, fields: &[(String, String)], value: &Value, path: &str) {
    let obj = value
        .as_object()
        .unwrap_or_else(|| panic!("{path}: {full} must be a struct"));
    let rust: Vec<&String> = obj.keys().collect();
    let msg: Vec<&String> = fields.iter().map(|(_, n)| n).collect();
    assert_eq!(rust, msg, "{path}: field names/order of {full}");
    let pkg = full.split('/').next().unwrap_or("");
    for (ty, name) in fields {
        check_value(pkg, ty, &obj[name], &format!("{path}.{name}"));
    }
}

fn check<T: Serialize + Default>(full: &str) {
    let value = serde_json::to_value(T::default()).expect("serialises");
    check_object(full, &value, full);
}

fn check_srv<Req: Serialize + Default, Resp: Serialize + Default>(name: &str) {
    let path = repo_root().join("msgs/srv").join(format!("{name}.srv"));
    let text = std::fs::read_to_string(&path).expect("srv file");
    let (req, resp) = text.split_once("---").expect("request --- response");
    let mut req_fields = parse_fields(req);
    if req_fields.is_empty() {
        // rosidl gives empty messages one placeholder byte.
        req_fields.push(("uint8".into(), "structure_needs_at_least_one_member".into()));
    }
    let full = format!("edam_msgs/{name}");
    check_fields(
        &full,
        &req_fields,
        &serde_json::to_value(Req::default()).expect("ser"),
        &format!("{name}.request"),
    );
    check_fields(
        &full,
        &parse_fields(resp),
        &serde_json::to_value(Resp::default()).expect("ser"),
        &format!("{name}.response"),
    );
}

#[test]
fn standard_messages_match_their_definitions() {
    check::<Time>("builtin_interfaces/Time");
    check::<Duration>("builtin_interfaces/Duration");
    check::<Header>("std_msgs/Header");
    check::<ColorRgba>("std_msgs/ColorRGBA");
    check::<Image>("sensor_msgs/Image");
    check::<CompressedImage>("sensor_msgs/CompressedImage");
    check::<CameraInfo>("sensor_msgs/CameraInfo");
    check::<PoseMsg>("geometry_msgs/Pose");
    check::<PoseStamped>("geometry_msgs/PoseStamped");
    check::<TransformStamped>("geometry_msgs/TransformStamped");
    check::<Path>("nav_msgs/Path");
    check::<TfMessage>("tf2_msgs/TFMessage");
    check::<Marker>("visualization_msgs/Marker");
    check::<DiagnosticStatus>("diagnostic_msgs/DiagnosticStatus");
    check::<DiagnosticArray>("diagnostic_msgs/DiagnosticArray");
    check::<Clock>("rosgraph_msgs/Clock");
}

#[test]
fn edam_messages_match_msgs_folder() {
    check::<PseudoRgbd>("edam_msgs/PseudoRgbd");
    check::<Keyframe>("edam_msgs/Keyframe");
    check::<MeshChunk>("edam_msgs/MeshChunk");
    check::<KeyframePose>("edam_msgs/KeyframePose");
    check::<KeyframePoses>("edam_msgs/KeyframePoses");
    check_srv::<SaveMapRequest, SaveMapResponse>("SaveMap");
    check_srv::<ResetTrackerRequest, ResetTrackerResponse>("ResetTracker");
}

#[test]
fn the_check_catches_a_wrong_order() {
    let fields = parse_fields("uint32 width\nuint32 height\n");
    let value = serde_json::json!({"height": 1, "width": 2});
    let r = std::panic::catch_unwind(|| check_fields("x/Y", &fields, &value, "Y"));
    assert!(r.is_err(), "a swapped field order must fail");
}
