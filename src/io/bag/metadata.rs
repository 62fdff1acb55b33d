//! rosbag2's `metadata.yaml`: read (versions 4 to 9, as rosbag2 and rosbags write them) and
//! written as version 8, the newest layout whose `offered_qos_profiles` is still a YAML string,
//! which Humble's and Jazzy's `ros2 bag` and rosbags all read.

use serde::Serialize;
use serde_yaml::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::BagTopic;
use crate::io::IoError;

/// The version [`write`] produces.
pub const WRITTEN_VERSION: u64 = 8;

/// What edam needs from a metadata.yaml.
#[derive(Debug, Clone)]
pub(crate) struct Metadata {
    /// `mcap` or `sqlite3`.
    pub storage_identifier: String,
    /// The storage files, resolved against the bag folder, in recording order.
    pub files: Vec<PathBuf>,
    /// Topics with their counts.
    pub topics: Vec<BagTopic>,
    /// First log time, nanoseconds (None for an empty bag).
    pub start_time_ns: Option<u64>,
    /// Last log time, nanoseconds.
    pub end_time_ns: Option<u64>,
}

struct Fields<'a> {
    path: &'a Path,
}

impl Fields<'_> {
    fn err(&self, field: &str, message: impl Into<String>) -> IoError {
        IoError::BagMetadata {
            path: self.path.to_path_buf(),
            field: field.to_string(),
            message: message.into(),
        }
    }

    fn get<'v>(&self, map: &'v Value, parent: &str, key: &str) -> Result<&'v Value, IoError> {
        map.get(key)
            .ok_or_else(|| self.err(&format!("{parent}.{key}"), "missing"))
    }

    fn u64(&self, map: &Value, parent: &str, key: &str) -> Result<u64, IoError> {
        let v = self.get(map, parent, key)?;
        // rosbag2 writes times as integers; a negative or fractional value is damage.
        v.as_u64().ok_or_else(|| {
            self.err(
                &format!("{parent}.{key}"),
                format!("expected a non-negative integer, got {}", show(v)),
            )
        })
    }

    fn str<'v>(&self, map: &'v Value, parent: &str, key: &str) -> Result<&'v str, IoError> {
        let v = self.get(map, parent, key)?;
        v.as_str().ok_or_else(|| {
            self.err(
                &format!("{parent}.{key}"),
                format!("expected a string, got {}", show(v)),
            )
        })
    }

    fn opt_str<'v>(&self, map: &'v Value, key: &str) -> Option<&'v str> {
        map.get(key).and_then(Value::as_str)
    }

    fn seq<'v>(&self, map: &'v Value, parent: &str, key: &str) -> Result<&'v [Value], IoError> {
        let v = self.get(map, parent, key)?;
        v.as_sequence().map(Vec::as_slice).ok_or_else(|| {
            self.err(
                &format!("{parent}.{key}"),
                format!("expected a list, got {}", show(v)),
            )
        })
    }
}

fn show(v: &Value) -> String {
    let s = serde_yaml::to_string(v).unwrap_or_default();
    let s = s.trim();
    if s.chars().count() > 60 {
        format!("{}...", s.chars().take(60).collect::<String>())
    } else {
        s.to_string()
    }
}

/// Parses the text of `path` (a metadata.yaml in `dir`).
pub(crate) fn parse(text: &str, path: &Path, dir: &Path) -> Result<Metadata, IoError> {
    let f = Fields { path };
    let doc: Value = serde_yaml::from_str(text).map_err(|e| IoError::Parse {
        path: path.to_path_buf(),
        line: e.location().map_or(0, |l| l.line()),
        message: format!("not YAML: {e}"),
    })?;
    let root = "rosbag2_bagfile_information";
    let info = doc
        .get(root)
        .ok_or_else(|| f.err(root, "missing: not a rosbag2 metadata.yaml"))?;
    let version = f.u64(info, root, "version")?;
    if !(1..=9).contains(&version) {
        return Err(IoError::BagUnsupported {
            path: path.to_path_buf(),
            what: "metadata version",
            got: version.to_string(),
            expected: "1 to 9",
        });
    }
    let storage_identifier = f.str(info, root, "storage_identifier")?.to_string();
    // Older rosbag2 stored "bag/bag_0.db3"; rosbags and rosbag2 resolve by file name.
    let files = f
        .seq(info, root, "relative_file_paths")?
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let rel = v.as_str().ok_or_else(|| {
                f.err(
                    &format!("{root}.relative_file_paths[{i}]"),
                    format!("expected a string, got {}", show(v)),
                )
            })?;
            let direct = dir.join(rel);
            if direct.is_file() {
                return Ok(direct);
            }
            let by_name = Path::new(rel)
                .file_name()
                .map(|n| dir.join(n))
                .unwrap_or(direct.clone());
            if by_name.is_file() {
                Ok(by_name)
            } else {
                Err(IoError::Missing {
                    path: direct,
                    expected: format!("the storage file listed in {}", path.display()),
                })
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mode = f.opt_str(info, "compression_mode").unwrap_or("");
    if !mode.is_empty() && !mode.eq_ignore_ascii_case("none") {
        return Err(IoError::BagUnsupported {
            path: path.to_path_buf(),
            what: "compression_mode",
            got: format!(
                "{mode} ({})",
                f.opt_str(info, "compression_format").unwrap_or("")
            ),
            expected: "no rosbag2 compression (MCAP's own chunk compression is read); \
                       decompress with `ros2 bag convert`",
        });
    }
    let mut topics = Vec::new();
    for (i, entry) in f
        .seq(info, root, "topics_with_message_count")?
        .iter()
        .enumerate()
    {
        let at = format!("{root}.topics_with_message_count[{i}]");
        let meta = f.get(entry, &at, "topic_metadata")?;
        let meta_at = format!("{at}.topic_metadata");
        let format = f.str(meta, &meta_at, "serialization_format")?;
        if format != "cdr" {
            return Err(IoError::BagUnsupported {
                path: path.to_path_buf(),
                what: "serialization_format",
                got: format.to_string(),
                expected: "cdr",
            });
        }
        let qos = match meta.get("offered_qos_profiles") {
            None | Some(Value::Null) => String::new(),
            Some(Value::String(s)) => s.clone(),
            // Version 9 stores the list itself; edam hands QoS on as the YAML text.
            Some(other) => serde_yaml::to_string(other)
                .map(|s| s.trim_end().to_string())
                .unwrap_or_default(),
        };
        topics.push(BagTopic {
            name: f.str(meta, &meta_at, "name")?.to_string(),
            type_name: f.str(meta, &meta_at, "type")?.to_string(),
            message_count: f.u64(entry, &at, "message_count")?,
            offered_qos_profiles: qos,
        });
    }
    let message_count = f.u64(info, root, "message_count")?;
    let (start_time_ns, end_time_ns) = if message_count == 0 {
        (None, None)
    } else {
        let start = f.u64(
            f.get(info, root, "starting_time")?,
            &format!("{root}.starting_time"),
            "nanoseconds_since_epoch",
        )?;
        let duration = f.u64(
            f.get(info, root, "duration")?,
            &format!("{root}.duration"),
            "nanoseconds",
        )?;
        (Some(start), Some(start.saturating_add(duration)))
    };
    Ok(Metadata {
        storage_identifier,
        files,
        topics,
        start_time_ns,
        end_time_ns,
    })
}

#[derive(Serialize)]
struct Nanoseconds {
    nanoseconds: u64,
}

#[derive(Serialize)]
struct SinceEpoch {
    nanoseconds_since_epoch: u64,
}

#[derive(Serialize)]
struct TopicMetadataOut<'a> {
    name: &'a str,
    #[serde(rename = "type")]
    type_name: &'a str,
    serialization_format: &'a str,
    offered_qos_profiles: &'a str,
    type_description_hash: &'a str,
}

#[derive(Serialize)]
struct TopicOut<'a> {
    topic_metadata: TopicMetadataOut<'a>,
    message_count: u64,
}

#[derive(Serialize)]
struct FileOut<'a> {
    path: &'a str,
    starting_time: SinceEpoch,
    duration: Nanoseconds,
    message_count: u64,
}

#[derive(Serialize)]
struct InfoOut<'a> {
    version: u64,
    storage_identifier: &'a str,
    duration: Nanoseconds,
    starting_time: SinceEpoch,
    message_count: u64,
    topics_with_message_count: Vec<TopicOut<'a>>,
    compression_format: &'a str,
    compression_mode: &'a str,
    relative_file_paths: Vec<&'a str>,
    files: Vec<FileOut<'a>>,
    custom_data: BTreeMap<String, String>,
    ros_distro: &'a str,
}

#[derive(Serialize)]
struct DocOut<'a> {
    rosbag2_bagfile_information: InfoOut<'a>,
}

/// The metadata.yaml text of a one-file MCAP bag. Times are log times in nanoseconds; rosbag2's
/// duration is last minus first.
pub(crate) fn write(
    file_name: &str,
    topics: &[BagTopic],
    start_end_ns: Option<(u64, u64)>,
) -> String {
    let (start, end) = start_end_ns.unwrap_or((0, 0));
    let total: u64 = topics.iter().map(|t| t.message_count).sum();
    let doc = DocOut {
        rosbag2_bagfile_information: InfoOut {
            version: WRITTEN_VERSION,
            storage_identifier: "mcap",
            duration: Nanoseconds {
                nanoseconds: end - start,
            },
            starting_time: SinceEpoch {
                nanoseconds_since_epoch: start,
            },
            message_count: total,
            topics_with_message_count: topics
                .iter()
                .map(|t| TopicOut {
                    topic_metadata: TopicMetadataOut {
                        name: &t.name,
                        type_name: &t.type_name,
                        serialization_format: "cdr",
                        offered_qos_profiles: &t.offered_qos_profiles,
                        // RIHS01 hashes are optional in rosbag2 and rosbags; edam does not
                        // compute them.
                        type_description_hash: "",
                    },
                    message_count: t.message_count,
                })
                .collect(),
            compression_format: "",
            compression_mode: "",
            relative_file_paths: vec![file_name],
            files: vec![FileOut {
                path: file_name,
                starting_time: SinceEpoch {
                    nanoseconds_since_epoch: start,
                },
                duration: Nanoseconds {
                    nanoseconds: end - start,
                },
                message_count: total,
            }],
            custom_data: BTreeMap::new(),
            // The message layouts edam writes (Marker in particular) are Jazzy's.
            ros_distro: "jazzy",
        },
    };
    // Serialising plain structs of strings and integers cannot fail.
    serde_yaml::to_string(&doc).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topic(name: &str, n: u64) -> BagTopic {
        BagTopic {
            name: name.into(),
            type_name: "sensor_msgs/msg/Image".into(),
            message_count: n,
            offered_qos_profiles: "- history: 1\n  depth: 5".into(),
        }
    }

    #[test]
    fn written_metadata_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("b_0.mcap"), b"").unwrap();
        let text = write(
            "b_0.mcap",
            &[topic("/a", 3), topic("/b", 0)],
            Some((10, 25)),
        );
        let path = dir.path().join("metadata.yaml");
        let m = parse(&text, &path, dir.path()).unwrap();
        assert_eq!(m.storage_identifier, "mcap");
        assert_eq!(m.files, vec![dir.path().join("b_0.mcap")]);
        assert_eq!(m.topics, vec![topic("/a", 3), topic("/b", 0)]);
        assert_eq!((m.start_time_ns, m.end_time_ns), (Some(10), Some(25)));
    }

    #[test]
    fn errors_name_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metadata.yaml");
        let text = write("b_0.mcap", &[topic("/a", 3)], Some((10, 25)));
        std::fs::write(dir.path().join("b_0.mcap"), b"").unwrap();
        let broken = text.replace("  storage_identifier: mcap\n", "");
        assert_ne!(broken, text);
        let e = parse(&broken, &path, dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("rosbag2_bagfile_information.storage_identifier") && e.contains("missing"),
            "{e}"
        );
        let e = parse("a: [1", &path, dir.path()).unwrap_err().to_string();
        assert!(e.contains("not YAML"), "{e}");
        let e = parse("x: 1", &path, dir.path()).unwrap_err().to_string();
        assert!(e.contains("rosbag2_bagfile_information"), "{e}");
        std::fs::remove_file(dir.path().join("b_0.mcap")).unwrap();
        let e = parse(&text, &path, dir.path()).unwrap_err().to_string();
        assert!(e.contains("b_0.mcap") && e.contains("missing"), "{e}");
    }

    #[test]
    fn version_9_qos_lists_become_yaml_text() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("x.db3"), b"").unwrap();
        let text = "rosbag2_bagfile_information:
  version: 9
  storage_identifier: sqlite3
  relative_file_paths: [x.db3]
  message_count: 0
  topics_with_message_count:
    - message_count: 0
      topic_metadata:
        name: /t
        type: std_msgs/msg/Header
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
";
        let m = parse(text, &dir.path().join("metadata.yaml"), dir.path()).unwrap();
        assert_eq!(m.start_time_ns, None);
        let qos: Value = serde_yaml::from_str(&m.topics[0].offered_qos_profiles).unwrap();
        assert_eq!(qos[0]["depth"].as_u64(), Some(10));
    }
}
