//! Node parameters: the ROS 2 params YAML (`node: ros__parameters: ...`), typed config
//! structs, and their declaration as ROS parameters so `ros2 param list/get/set` works.
//!
//! Each node's configuration is a serde struct with documented defaults. The file's section
//! for the node (plus the `/**` wildcard section) is merged over the defaults, deserialised
//! with `deny_unknown_fields` (a misspelt parameter is an error that names it) and validated.
//! The merged tree is flattened into dotted ROS parameter names (`tsdf.voxel_size_m`); arrays
//! of structs get index components (`tracker.level_settings.0.max_iterations`).

use std::collections::BTreeMap;
use std::path::Path;

use ros2_client::ParameterValue;
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::{Map, Value};

use super::RosError;

/// The most components (`a.b.c` has 3) a parameter name may have; edam's own have at most a few.
pub const MAX_NAME_DEPTH: usize = 64;

/// The parsed parameter file: node name -> its (nested) parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParamsFile {
    sections: BTreeMap<String, Value>,
    source: String,
}

impl ParamsFile {
    /// Reads and parses `path` (I/O is here because this is glue, not a core module).
    pub fn read(path: &Path) -> Result<Self, RosError> {
        let text = std::fs::read_to_string(path).map_err(|e| RosError::ParamsFile {
            path: path.to_path_buf(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses the text of a params file; `source` names it in errors.
    pub fn parse(text: &str, source: &str) -> Result<Self, RosError> {
        let err = |message: String| RosError::ParamsFile {
            path: source.into(),
            message,
        };
        let root: Value = serde_yaml::from_str(text).map_err(|e| err(format!("not YAML: {e}")))?;
        let mut sections = BTreeMap::new();
        let Value::Object(nodes) = root else {
            if root.is_null() {
                return Ok(Self {
                    sections,
                    source: source.into(),
                });
            }
            return Err(err(
                "expected a mapping of node names to `ros__parameters`".into()
            ));
        };
        for (node, body) in nodes {
            let params = body
                .get("ros__parameters")
                .cloned()
                .ok_or_else(|| err(format!("section `{node}` has no `ros__parameters` key")))?;
            if !params.is_object() {
                return Err(err(format!("`{node}.ros__parameters` must be a mapping")));
            }
            // Accept both nested maps and dotted keys, as ROS 2 does.
            let flat = flatten(&params);
            // Rebuilding the tree recurses once per name component: a name of thousands of
            // components (possible with YAML's explicit keys) would overflow the stack.
            if let Some((name, depth)) = flat
                .keys()
                .map(|k| (k, k.split('.').count()))
                .find(|(_, depth)| *depth > MAX_NAME_DEPTH)
            {
                let shown: String = name.chars().take(40).collect();
                return Err(err(format!(
                    "`{node}.ros__parameters`: the parameter name `{shown}...` has {depth} \
                     components, at most {MAX_NAME_DEPTH} are read"
                )));
            }
            let node = node.trim_start_matches('/').to_string();
            sections.insert(node, unflatten(flat));
        }
        Ok(Self {
            sections,
            source: source.into(),
        })
    }

    /// The file's name (for messages).
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Node names with a section.
    pub fn nodes(&self) -> impl Iterator<Item = &str> {
        self.sections.keys().map(String::as_str)
    }

    /// The ROS built-in `use_sim_time` for `node` (its section, else the `**` section).
    pub fn use_sim_time(&self, node: &str) -> bool {
        [node, "**"]
            .iter()
            .find_map(|s| {
                self.sections
                    .get(*s)
                    .and_then(|v| v.get("use_sim_time"))
                    .and_then(Value::as_bool)
            })
            .unwrap_or(false)
    }

    /// The configuration of `node`: defaults, then the `**` wildcard section, then the node's.
    /// Unknown names and wrong types are errors naming the file, the node and the parameter.
    pub fn config_for<T: Serialize + DeserializeOwned + Default>(
        &self,
        node: &str,
    ) -> Result<T, RosError> {
        let defaults = serde_json::to_value(T::default()).map_err(|e| RosError::Param {
            node: node.into(),
            name: String::new(),
            message: format!("defaults do not serialise: {e}"),
        })?;
        let mut flat = flatten(&defaults);
        let known: Vec<String> = flat.keys().cloned().collect();
        for section in ["**", node] {
            if let Some(v) = self.sections.get(section) {
                for (k, value) in flatten(v) {
                    if k == "use_sim_time" {
                        // ROS's own parameter, handled by the node runtime.
                        continue;
                    }
                    if section == "**" && !is_known(&known, &k) {
                        // Wildcard parameters are for whichever node declares them.
                        continue;
                    }
                    // A new key inside an enum (e.g. another robust loss) replaces the
                    // default variant's keys below the same parent.
                    if !is_known(&known, &k)
                        && let Some((parent, _)) = k.rsplit_once('.')
                    {
                        flat.retain(|key, _| !key.starts_with(&format!("{parent}.")));
                    }
                    flat.insert(k, value);
                }
            }
        }
        let merged = unflatten(flat);
        // Through serde_path_to_error: serde's own errors name a misspelt field but not the
        // field of a bad value (`unknown variant 'sometimes', expected 'best_effort' or
        // 'reliable'` said nothing of `image_reliability`).
        serde_path_to_error::deserialize(merged).map_err(|e| RosError::Param {
            node: node.into(),
            name: parameter_name(e.path()),
            message: format!("{}: {}", self.source, e.inner()),
        })
    }
}

fn is_known(known: &[String], key: &str) -> bool {
    known.iter().any(|k| k == key)
}

/// The dotted ROS parameter name (`levels.1.a`, as [`flatten`] writes them) of the place a
/// deserialisation error points at; empty for the whole configuration.
fn parameter_name(path: &serde_path_to_error::Path) -> String {
    use serde_path_to_error::Segment;
    path.iter()
        .filter_map(|s| match s {
            Segment::Seq { index } => Some(index.to_string()),
            Segment::Map { key } => Some(key.clone()),
            Segment::Enum { variant } => Some(variant.clone()),
            Segment::Unknown => None,
        })
        .collect::<Vec<_>>()
        .join(".")
}

/// Flattens a JSON tree into dotted names. Arrays of primitives stay arrays; arrays of
/// objects get index components.
pub fn flatten(value: &Value) -> BTreeMap<String, Value> {
    let mut out = BTreeMap::new();
    flatten_into(value, String::new(), &mut out);
    out
}

fn flatten_into(value: &Value, prefix: String, out: &mut BTreeMap<String, Value>) {
    let join = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match value {
        Value::Object(map) => {
            for (k, v) in map {
                flatten_into(v, join(k), out);
            }
        }
        Value::Array(items) if items.iter().any(|v| v.is_object() || v.is_array()) => {
            for (i, v) in items.iter().enumerate() {
                flatten_into(v, join(&i.to_string()), out);
            }
        }
        other => {
            out.insert(prefix, other.clone());
        }
    }
}

/// The inverse of [`flatten`]: objects whose keys are exactly `0..n` become arrays.
pub fn unflatten(flat: BTreeMap<String, Value>) -> Value {
    let mut root = Map::new();
    for (key, value) in flat {
        let parts: Vec<&str> = key.split('.').collect();
        insert_path(&mut root, &parts, value);
    }
    arrays_from_indices(Value::Object(root))
}

fn insert_path(map: &mut Map<String, Value>, parts: &[&str], value: Value) {
    match parts {
        [] => {}
        [last] => {
            map.insert((*last).to_string(), value);
        }
        [first, rest @ ..] => {
            let entry = map
                .entry((*first).to_string())
                .or_insert_with(|| Value::Object(Map::new()));
            if !entry.is_object() {
                *entry = Value::Object(Map::new());
            }
            if let Value::Object(inner) = entry {
                insert_path(inner, rest, value);
            }
        }
    }
}

fn arrays_from_indices(value: Value) -> Value {
    match value {
        Value::Object(map) => {
            let n = map.len();
            let is_array = n > 0 && (0..n).all(|i| map.contains_key(&i.to_string()));
            if is_array {
                let mut items: Vec<(usize, Value)> = map
                    .into_iter()
                    .filter_map(|(k, v)| k.parse::<usize>().ok().map(|i| (i, v)))
                    .collect();
                items.sort_by_key(|(i, _)| *i);
                Value::Array(
                    items
                        .into_iter()
                        .map(|(_, v)| arrays_from_indices(v))
                        .collect(),
                )
            } else {
                Value::Object(
                    map.into_iter()
                        .map(|(k, v)| (k, arrays_from_indices(v)))
                        .collect(),
                )
            }
        }
        other => other,
    }
}

/// A JSON leaf as a ROS parameter value (`None` for `null`, which ROS cannot declare).
pub fn parameter_value(v: &Value) -> Option<ParameterValue> {
    Some(match v {
        Value::Null => return None,
        Value::Bool(b) => ParameterValue::Boolean(*b),
        Value::Number(n) => match n.as_i64() {
            Some(i) if !n.is_f64() => ParameterValue::Integer(i),
            _ => ParameterValue::Double(n.as_f64()?),
        },
        Value::String(s) => ParameterValue::String(s.clone()),
        Value::Array(items) => {
            if items.iter().all(Value::is_boolean) {
                ParameterValue::BooleanArray(items.iter().filter_map(Value::as_bool).collect())
            } else if items.iter().all(|v| v.is_i64() || v.is_u64()) {
                ParameterValue::IntegerArray(items.iter().filter_map(Value::as_i64).collect())
            } else if items.iter().all(Value::is_number) {
                ParameterValue::DoubleArray(items.iter().filter_map(Value::as_f64).collect())
            } else {
                ParameterValue::StringArray(
                    items
                        .iter()
                        .map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_string))
                        .collect(),
                )
            }
        }
        Value::Object(_) => return None,
    })
}

/// The dotted parameters of a configuration, for declaring them.
pub fn declared_parameters<T: Serialize>(config: &T) -> Vec<(String, ParameterValue)> {
    let Ok(value) = serde_json::to_value(config) else {
        return Vec::new();
    };
    flatten(&value)
        .into_iter()
        .filter_map(|(k, v)| parameter_value(&v).map(|p| (k, p)))
        .collect()
}

/// Node options declaring every parameter of `config` and serving them. Parameters are read
/// at start: the validator refuses run-time changes (other than to the current value) with a
/// message saying so, instead of accepting a value that would silently have no effect.
pub fn node_options<T: Serialize>(config: &T, use_sim_time: bool) -> ros2_client::NodeOptions {
    let declared = declared_parameters(config);
    let current: BTreeMap<String, ParameterValue> = declared.iter().cloned().collect();
    let mut options = ros2_client::NodeOptions::new()
        .enable_rosout(true)
        .start_parameter_services(true)
        .declare_parameter("use_sim_time", ParameterValue::Boolean(use_sim_time));
    for (name, value) in declared {
        options = options.declare_parameter(&name, value);
    }
    options.parameter_validator(Box::new(move |name, value| match current.get(name) {
        Some(v) if v == value => Ok(()),
        Some(_) => Err(format!(
            "{name} is read when the node starts; change it in the params file and restart the node"
        )),
        None => Err(format!("{name} is not a parameter of this node")),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        a: f64,
        b: Vec<f64>,
    }
    #[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Cfg {
        name: String,
        n: u32,
        inner: Inner,
        levels: Vec<Inner>,
        flag: bool,
    }
    impl Default for Inner {
        fn default() -> Self {
            Self {
                a: 1.5,
                b: vec![1.0, 2.0],
            }
        }
    }
    impl Default for Cfg {
        fn default() -> Self {
            Self {
                name: "x".into(),
                n: 3,
                inner: Inner::default(),
                levels: vec![Inner::default(), Inner::default()],
                flag: false,
            }
        }
    }

    #[test]
    fn file_values_override_defaults_nested_or_dotted() {
        let text = "/**:\n  ros__parameters:\n    flag: true\n    other_node_param: 3\nnode:\n  ros__parameters:\n    n: 7\n    inner:\n      a: 2.5\n    levels.1.a: 9.0\n";
        let f = ParamsFile::parse(text, "test.yaml").unwrap();
        let c: Cfg = f.config_for("node").unwrap();
        assert_eq!(c.n, 7);
        assert_eq!(c.inner.a, 2.5);
        assert_eq!(c.inner.b, vec![1.0, 2.0]);
        assert_eq!(c.levels[1].a, 9.0);
        assert_eq!(c.levels[0].a, 1.5);
        assert!(c.flag);
        let other: Cfg = f.config_for("absent").unwrap();
        assert_eq!(other.n, 3);
    }

    #[test]
    fn unknown_and_mistyped_parameters_are_named() {
        let f = ParamsFile::parse("node:\n  ros__parameters:\n    nn: 7\n", "p.yaml").unwrap();
        let e = f.config_for::<Cfg>("node").unwrap_err().to_string();
        assert!(
            e.contains("nn") && e.contains("p.yaml") && e.contains("node"),
            "{e}"
        );
        // A bad value is named by its dotted parameter name, nested or in an array.
        for (yaml, name) in [
            ("n: -1", "parameter n:"),
            ("inner:\n      a: fast", "parameter inner.a:"),
            ("levels.1.b: [1.0, x]", "parameter levels.1.b.1:"),
        ] {
            let text = format!("node:\n  ros__parameters:\n    {yaml}\n");
            let f = ParamsFile::parse(&text, "p.yaml").unwrap();
            let e = f.config_for::<Cfg>("node").unwrap_err().to_string();
            assert!(e.contains(name) && e.contains("p.yaml"), "{yaml}: {e}");
        }
        assert!(ParamsFile::parse("node: 3\n", "p.yaml").is_err());
        assert!(ParamsFile::parse("node:\n  other: {}\n", "p.yaml").is_err());
        assert!(ParamsFile::parse(": : :\n", "p.yaml").is_err());
    }

    /// Found by reading the parser for the fuzz target: a dotted name of 100 000 components
    /// recursed once per component (insert, array rebuild, drop) and overflowed the stack. Names
    /// deeper than [`MAX_NAME_DEPTH`] are refused with an error naming the section.
    #[test]
    fn a_parameter_name_with_too_many_components_is_refused() {
        let key = vec!["a"; 100_000].join(".");
        // An explicit key (`? key`): YAML's implicit keys stop at 1024 characters.
        let text = format!("node:\n  ros__parameters:\n    ? {key}\n    : 1\n");
        let e = ParamsFile::parse(&text, "deep.yaml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("deep.yaml") && e.contains("node") && e.contains("100000 components"),
            "{e}"
        );
        let ok = format!("node:\n  ros__parameters:\n    {}: 1\n", ["a"; 8].join("."));
        assert!(ParamsFile::parse(&ok, "ok.yaml").is_ok());
    }

    #[test]
    fn declared_names_round_trip() {
        let c = Cfg::default();
        let params = declared_parameters(&c);
        let names: Vec<&str> = params.iter().map(|(n, _)| n.as_str()).collect();
        assert!(names.contains(&"inner.a"));
        assert!(names.contains(&"levels.1.b"));
        assert!(params.contains(&("n".to_string(), ParameterValue::Integer(3))));
        assert!(params.contains(&("inner.a".to_string(), ParameterValue::Double(1.5))));
        let flat = flatten(&serde_json::to_value(&c).unwrap());
        let back: Cfg = serde_json::from_value(unflatten(flat)).unwrap();
        assert_eq!(back, c);
    }
}
