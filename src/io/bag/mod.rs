//! rosbag2 recordings: read MCAP and sqlite3 (`.db3`) bags, single files or rosbag2 folders
//! (metadata.yaml and its storage files), and write rosbag2 folders with one MCAP file that
//! `ros2 bag` and `rosbags` read.
//!
//! Messages stay serialized (CDR with its 4-byte header, as stored): [`crate::msgs::cdr`]
//! decodes them, and a replayer can publish them without a round trip. Reading streams: MCAP
//! one decompressed chunk at a time, sqlite one row at a time.

mod mcap;
pub(crate) mod metadata;
mod sqlite;

use std::collections::HashSet;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use self::mcap::{McapFile, McapSink};
use self::sqlite::SqliteFile;
use super::{IoError, os_error};
use crate::msgs::cdr;

/// A topic recorded in a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagTopic {
    /// Topic name (`/endoscope/image_raw`).
    pub name: String,
    /// ROS type (`sensor_msgs/msg/Image`).
    pub type_name: String,
    /// Messages on the topic in the whole bag.
    pub message_count: u64,
    /// The publishers' QoS as rosbag2 stores it (YAML text; may be empty).
    pub offered_qos_profiles: String,
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagMessage {
    /// Topic name.
    pub topic: String,
    /// When the recorder received it, nanoseconds since the epoch.
    pub log_time_ns: u64,
    /// Serialized CDR, including the 4-byte encapsulation header.
    pub data: Vec<u8>,
}

enum StorageFile {
    // Boxed: the MCAP summary is large next to the sqlite state.
    Mcap(Box<McapFile>),
    Sqlite(SqliteFile),
}

impl StorageFile {
    fn open(path: &Path) -> Result<Self, IoError> {
        let mut head = [0u8; 16];
        let mut file = File::open(path).map_err(|e| os_error(path, "cannot open", e))?;
        let mut got = 0;
        while got < head.len() {
            match file.read(&mut head[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) => return Err(os_error(path, "cannot read", e)),
            }
        }
        // The content decides, not the extension: a renamed or mislabelled file gets an error
        // that says what it is not.
        if head.starts_with(self::mcap::MAGIC) {
            return McapFile::open(path).map(|f| Self::Mcap(Box::new(f)));
        }
        if head == *self::sqlite::MAGIC {
            return SqliteFile::open(path).map(Self::Sqlite);
        }
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let expected = match ext {
            "mcap" => "a .mcap file but no MCAP magic at its start",
            "db3" => "a .db3 file but not an SQLite database",
            _ => "neither an MCAP file nor an SQLite (.db3) database",
        };
        Err(IoError::NotABag {
            path: path.to_path_buf(),
            message: format!("{expected} (first bytes {})", hex_prefix(&head[..got])),
        })
    }

    fn topics(&self) -> &[BagTopic] {
        match self {
            Self::Mcap(f) => &f.topics,
            Self::Sqlite(f) => &f.topics,
        }
    }

    fn times(&self) -> (Option<u64>, Option<u64>) {
        match self {
            Self::Mcap(f) => (f.start_time_ns, f.end_time_ns),
            Self::Sqlite(f) => (f.start_time_ns, f.end_time_ns),
        }
    }

    fn messages(&self, wanted: Option<&HashSet<String>>) -> Result<MessageIter, IoError> {
        match self {
            Self::Mcap(f) => f.messages(wanted),
            Self::Sqlite(f) => f.messages(wanted),
        }
    }
}

type MessageIter = Box<dyn Iterator<Item = Result<BagMessage, IoError>>>;

fn hex_prefix(bytes: &[u8]) -> String {
    bytes
        .iter()
        .take(8)
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Reads a rosbag2 recording.
pub struct BagReader {
    path: PathBuf,
    files: Vec<StorageFile>,
    topics: Vec<BagTopic>,
    start_time_ns: Option<u64>,
    end_time_ns: Option<u64>,
}

impl BagReader {
    /// Opens a `.mcap` file, a `.db3` file, or a rosbag2 folder (its metadata.yaml and the
    /// storage files it lists, in order).
    pub fn open(path: &Path) -> Result<Self, IoError> {
        if path.is_dir() {
            return Self::open_dir(path);
        }
        if !path.exists() {
            return Err(IoError::Missing {
                path: path.to_path_buf(),
                expected: "a rosbag2 folder, a .mcap file or a .db3 file".into(),
            });
        }
        let file = StorageFile::open(path)?;
        let topics = file.topics().to_vec();
        let (start_time_ns, end_time_ns) = file.times();
        Ok(Self {
            path: path.to_path_buf(),
            files: vec![file],
            topics,
            start_time_ns,
            end_time_ns,
        })
    }

    fn open_dir(dir: &Path) -> Result<Self, IoError> {
        let yaml = dir.join("metadata.yaml");
        if !yaml.is_file() {
            return Err(IoError::NotABag {
                path: dir.to_path_buf(),
                message: "a folder without metadata.yaml (a rosbag2 folder has one; \
                          `ros2 bag reindex` can recreate it), or give a .mcap / .db3 file"
                    .into(),
            });
        }
        let text = std::fs::read_to_string(&yaml).map_err(|e| os_error(&yaml, "cannot read", e))?;
        let meta = metadata::parse(&text, &yaml, dir)?;
        if meta.storage_identifier != "mcap" && meta.storage_identifier != "sqlite3" {
            return Err(IoError::BagUnsupported {
                path: yaml,
                what: "storage_identifier",
                got: meta.storage_identifier,
                expected: "mcap or sqlite3",
            });
        }
        let files = meta
            .files
            .iter()
            .map(|f| StorageFile::open(f))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            path: dir.to_path_buf(),
            files,
            topics: meta.topics,
            start_time_ns: meta.start_time_ns,
            end_time_ns: meta.end_time_ns,
        })
    }

    /// The bag's path as opened.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The topics, with message counts and QoS.
    pub fn topics(&self) -> &[BagTopic] {
        &self.topics
    }

    /// First log time, nanoseconds (None for an empty bag).
    pub fn start_time_ns(&self) -> Option<u64> {
        self.start_time_ns
    }

    /// Last log time, nanoseconds (None for an empty bag).
    pub fn end_time_ns(&self) -> Option<u64> {
        self.end_time_ns
    }

    /// The messages of the given topics (all if `None`) in log-time order across all files,
    /// read as they are consumed. A topic not in the bag is an error.
    pub fn messages(
        &mut self,
        topics: Option<&[String]>,
    ) -> Result<impl Iterator<Item = Result<BagMessage, IoError>> + '_, IoError> {
        let wanted: Option<HashSet<String>> = match topics {
            None => None,
            Some(list) => {
                for name in list {
                    if !self.topics.iter().any(|t| &t.name == name) {
                        return Err(IoError::BagTopic {
                            path: self.path.clone(),
                            topic: name.clone(),
                            message: format!(
                                "not in the bag; it has {}",
                                self.topics
                                    .iter()
                                    .map(|t| t.name.as_str())
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ),
                        });
                    }
                }
                Some(list.iter().cloned().collect())
            }
        };
        let sources = self
            .files
            .iter()
            .map(|f| f.messages(wanted.as_ref()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Merge::new(sources))
    }
}

/// Merges per-file streams by log time (ties: earlier file first). rosbag2 splits files in
/// time, so this is usually a concatenation, but overlapping files are ordered correctly too.
struct Merge {
    sources: Vec<MessageIter>,
    heads: Vec<Option<BagMessage>>,
    primed: bool,
    failed: bool,
}

impl Merge {
    fn new(sources: Vec<MessageIter>) -> Self {
        let heads = sources.iter().map(|_| None).collect();
        Self {
            sources,
            heads,
            primed: false,
            failed: false,
        }
    }

    fn refill(&mut self, i: usize) -> Result<(), IoError> {
        self.heads[i] = self.sources[i].next().transpose()?;
        Ok(())
    }
}

impl Iterator for Merge {
    type Item = Result<BagMessage, IoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        if !self.primed {
            self.primed = true;
            for i in 0..self.sources.len() {
                if let Err(e) = self.refill(i) {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
        let best = self
            .heads
            .iter()
            .enumerate()
            .filter_map(|(i, h)| h.as_ref().map(|m| (m.log_time_ns, i)))
            .min()?
            .1;
        let message = self.heads[best].take();
        if let Err(e) = self.refill(best) {
            self.failed = true;
            return Some(Err(e));
        }
        message.map(Ok)
    }
}

struct WriterTopic {
    topic: BagTopic,
    channel_id: u16,
}

/// Writes a rosbag2 folder: `DIR/metadata.yaml` and `DIR/<name>_0.mcap` (MCAP profile `ros2`,
/// `ros2msg` schemas from [`cdr::message_definition`], `cdr` messages, zstd chunks).
///
/// Call [`BagWriter::finish`]; a writer dropped without it still closes the MCAP file and writes
/// metadata.yaml (so an interrupted recorder leaves a readable bag), but cannot report errors.
pub struct BagWriter {
    dir: PathBuf,
    file_name: String,
    sink: Option<McapSink>,
    topics: Vec<WriterTopic>,
    time_range: Option<(u64, u64)>,
}

impl BagWriter {
    /// Creates the folder `dir` (refusing one that exists and is not empty) and its MCAP file.
    pub fn create(dir: &Path) -> Result<Self, IoError> {
        if dir.exists() {
            let empty = dir.is_dir()
                && std::fs::read_dir(dir)
                    .map_err(|e| os_error(dir, "cannot list", e))?
                    .next()
                    .is_none();
            if !empty {
                return Err(IoError::OutputExists {
                    path: dir.to_path_buf(),
                    message: "the output bag folder exists and is not empty; choose a new \
                              folder (edam never overwrites a recording)"
                        .into(),
                });
            }
        }
        super::create_dir(dir)?;
        let stem = dir
            .file_name()
            .and_then(|n| n.to_str())
            .filter(|n| !n.is_empty())
            .unwrap_or("bag");
        let file_name = format!("{stem}_0.mcap");
        let sink = McapSink::create(&dir.join(&file_name))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            file_name,
            sink: Some(sink),
            topics: Vec::new(),
            time_range: None,
        })
    }

    fn topic_error(&self, topic: &str, message: String) -> IoError {
        IoError::BagTopic {
            path: self.dir.clone(),
            topic: topic.to_string(),
            message,
        }
    }

    /// Declares a topic of ROS type `type_name` (`pkg/msg/Type`). Types edam has no definition
    /// for are recorded with an empty schema, as rosbag2 does when a definition is not found;
    /// readers then need the type from elsewhere. Declaring a topic again with the same type is
    /// a no-op; with another type it is an error.
    pub fn add_topic(
        &mut self,
        name: &str,
        type_name: &str,
        offered_qos_profiles: &str,
    ) -> Result<(), IoError> {
        if name.is_empty() {
            return Err(self.topic_error(name, "empty topic name".into()));
        }
        let parts: Vec<&str> = type_name.split('/').collect();
        if parts.len() != 3 || parts.iter().any(|p| p.is_empty()) {
            return Err(self.topic_error(
                name,
                format!("type '{type_name}' is not of the form pkg/msg/Type"),
            ));
        }
        if let Some(t) = self.topics.iter().find(|t| t.topic.name == name) {
            if t.topic.type_name == type_name {
                return Ok(());
            }
            return Err(self.topic_error(
                name,
                format!(
                    "already declared with type {}, now {type_name}",
                    t.topic.type_name
                ),
            ));
        }
        let definition = cdr::message_definition(type_name).unwrap_or_default();
        let sink = self.sink.as_mut().ok_or_else(|| IoError::Format {
            path: self.dir.clone(),
            message: "the bag is already finished".into(),
        })?;
        let channel_id = sink.add_channel(name, type_name, &definition, offered_qos_profiles)?;
        self.topics.push(WriterTopic {
            topic: BagTopic {
                name: name.to_string(),
                type_name: type_name.to_string(),
                message_count: 0,
                offered_qos_profiles: offered_qos_profiles.to_string(),
            },
            channel_id,
        });
        Ok(())
    }

    /// Writes one serialized message (CDR with its 4-byte header) on a declared topic.
    pub fn write(&mut self, topic: &str, log_time_ns: u64, data: &[u8]) -> Result<(), IoError> {
        let Some(index) = self.topics.iter().position(|t| t.topic.name == topic) else {
            let declared: Vec<&str> = self.topics.iter().map(|t| t.topic.name.as_str()).collect();
            return Err(self.topic_error(
                topic,
                format!(
                    "not declared with add_topic (declared: {})",
                    if declared.is_empty() {
                        "none".to_string()
                    } else {
                        declared.join(", ")
                    }
                ),
            ));
        };
        // Plain CDR in either byte order, options holding at most a padding count.
        let is_cdr = data.len() >= cdr::HEADER_LEN
            && data[0] == 0
            && data[1] <= 1
            && data[2] == 0
            && data[3] <= 3;
        if !is_cdr {
            return Err(self.topic_error(
                topic,
                format!(
                    "{} bytes starting {} are not serialized CDR (expected the header 00 01 or \
                     00 00)",
                    data.len(),
                    hex_prefix(data)
                ),
            ));
        }
        let sink = self.sink.as_mut().ok_or_else(|| IoError::Format {
            path: self.dir.clone(),
            message: "the bag is already finished".into(),
        })?;
        sink.write(self.topics[index].channel_id, log_time_ns, data)?;
        self.topics[index].topic.message_count += 1;
        self.time_range = Some(match self.time_range {
            None => (log_time_ns, log_time_ns),
            Some((lo, hi)) => (lo.min(log_time_ns), hi.max(log_time_ns)),
        });
        Ok(())
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.topics.iter().map(|t| t.topic.message_count).sum()
    }

    fn close(&mut self) -> Result<(), IoError> {
        let Some(sink) = self.sink.take() else {
            return Ok(());
        };
        let topics: Vec<BagTopic> = self.topics.iter().map(|t| t.topic.clone()).collect();
        let yaml = metadata::write(&self.file_name, &topics, self.time_range);
        sink.finish(&yaml)?;
        super::write_file(&self.dir.join("metadata.yaml"), yaml.as_bytes())
    }

    /// Closes the MCAP file, writes metadata.yaml and returns the bag folder.
    pub fn finish(mut self) -> Result<PathBuf, IoError> {
        self.close()?;
        Ok(self.dir.clone())
    }
}

impl Drop for BagWriter {
    fn drop(&mut self) {
        if self.sink.is_some() {
            // Best effort: an unfinished bag is still worth keeping readable.
            if let Err(e) = self.close() {
                tracing::warn!("bag {} not closed cleanly: {e}", self.dir.display());
            }
        }
    }
}
