//! MCAP storage (rosbag2's default since Iron): the summary gives topics and counts, the
//! indexed reader yields messages in log-time order one decompressed chunk at a time.

use mcap::records::MessageHeader;
use mcap::sans_io::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::sans_io::{SummaryReadEvent, SummaryReader};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::{BagMessage, BagTopic};
use crate::io::{IoError, os_error};

/// First and last eight bytes of every MCAP file.
pub(crate) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

fn format_error(path: &Path, what: &str, e: impl std::fmt::Display) -> IoError {
    IoError::Format {
        path: path.to_path_buf(),
        message: format!("{what}: {e}"),
    }
}

/// An opened MCAP file: its topics and how to read its messages.
pub(crate) struct McapFile {
    path: PathBuf,
    /// `None` for a file without a summary section (or with one but no chunk index), which is
    /// read linearly in file order.
    summary: Option<mcap::Summary>,
    /// Channel id to topic name.
    channels: HashMap<u16, String>,
    pub topics: Vec<BagTopic>,
    pub start_time_ns: Option<u64>,
    pub end_time_ns: Option<u64>,
}

impl McapFile {
    /// Reads the summary (or, without one, scans the file once for channels and counts).
    pub fn open(path: &Path) -> Result<Self, IoError> {
        let mut file = File::open(path).map_err(|e| os_error(path, "cannot open", e))?;
        let len = file
            .metadata()
            .map_err(|e| os_error(path, "cannot stat", e))?
            .len();
        let mut head = [0u8; 8];
        let got = read_up_to(&mut file, &mut head).map_err(|e| os_error(path, "cannot read", e))?;
        if got < 8 || &head != MAGIC {
            return Err(IoError::NotABag {
                path: path.to_path_buf(),
                message: "no MCAP magic at the start of the file".into(),
            });
        }
        let mut tail = [0u8; 8];
        let tail_ok = len >= 16
            && file.seek(SeekFrom::End(-8)).is_ok()
            && file.read_exact(&mut tail).is_ok()
            && &tail == MAGIC;
        if !tail_ok {
            return Err(IoError::BagTruncated {
                path: path.to_path_buf(),
                message: format!(
                    "{len} bytes and no MCAP end magic (an interrupted recording or a partial \
                     copy); `mcap recover` or `ros2 bag reindex` can rebuild it"
                ),
            });
        }
        let summary = read_summary(&mut file, path, len)?;
        // Messages outside chunks are not in the chunk index: such files are read linearly.
        match summary {
            Some(s)
                if !s.chunk_indexes.is_empty()
                    || s.stats.as_ref().is_some_and(|st| st.message_count == 0) =>
            {
                Self::from_summary(path, s)
            }
            _ => Self::from_scan(path),
        }
    }

    fn from_summary(path: &Path, summary: mcap::Summary) -> Result<Self, IoError> {
        let counts = summary
            .stats
            .as_ref()
            .map(|s| s.channel_message_counts.clone());
        let mut channels = HashMap::new();
        let mut topics: Vec<BagTopic> = Vec::new();
        let mut ids: Vec<&u16> = summary.channels.keys().collect();
        ids.sort();
        for id in ids {
            let channel = &summary.channels[id];
            check_encoding(path, channel)?;
            channels.insert(*id, channel.topic.clone());
            let count = match &counts {
                Some(c) => c.get(id).copied().unwrap_or(0),
                // Without statistics the chunk indexes do not say per channel: count by
                // reading the message indexes would need a pass; 0 is what rosbags reports too.
                None => 0,
            };
            add_topic(&mut topics, channel, count);
        }
        let (start, end) = match &summary.stats {
            Some(s) if s.message_count > 0 => {
                (Some(s.message_start_time), Some(s.message_end_time))
            }
            Some(_) => (None, None),
            None => (
                summary
                    .chunk_indexes
                    .iter()
                    .map(|c| c.message_start_time)
                    .min(),
                summary
                    .chunk_indexes
                    .iter()
                    .map(|c| c.message_end_time)
                    .max(),
            ),
        };
        Ok(Self {
            path: path.to_path_buf(),
            summary: Some(summary),
            channels,
            topics,
            start_time_ns: start,
            end_time_ns: end,
        })
    }

    fn from_scan(path: &Path) -> Result<Self, IoError> {
        let mut channels = HashMap::new();
        let mut topics: Vec<BagTopic> = Vec::new();
        let (mut start, mut end) = (None::<u64>, None::<u64>);
        for message in linear_reader(path)? {
            let message = message.map_err(|e| format_error(path, "cannot read MCAP", e))?;
            let channel = &message.channel;
            if let std::collections::hash_map::Entry::Vacant(slot) = channels.entry(channel.id) {
                check_encoding(path, channel)?;
                slot.insert(channel.topic.clone());
                add_topic(&mut topics, channel, 0);
            }
            if let Some(t) = topics.iter_mut().find(|t| t.name == channel.topic) {
                t.message_count += 1;
            }
            start = Some(start.map_or(message.log_time, |s| s.min(message.log_time)));
            end = Some(end.map_or(message.log_time, |e| e.max(message.log_time)));
        }
        Ok(Self {
            path: path.to_path_buf(),
            summary: None,
            channels,
            topics,
            start_time_ns: start,
            end_time_ns: end,
        })
    }

    /// The messages of the wanted topics (all if `None`): in log-time order from an indexed
    /// file, in file order otherwise.
    pub fn messages(
        &self,
        wanted: Option<&HashSet<String>>,
    ) -> Result<Box<dyn Iterator<Item = Result<BagMessage, IoError>>>, IoError> {
        let keep: HashMap<u16, String> = self
            .channels
            .iter()
            .filter(|(_, topic)| wanted.is_none_or(|w| w.contains(*topic)))
            .map(|(id, topic)| (*id, topic.clone()))
            .collect();
        if keep.is_empty() {
            return Ok(Box::new(std::iter::empty()));
        }
        match &self.summary {
            Some(summary) => {
                let file =
                    File::open(&self.path).map_err(|e| os_error(&self.path, "cannot open", e))?;
                let file_len = file
                    .metadata()
                    .map_err(|e| os_error(&self.path, "cannot stat", e))?
                    .len();
                let mut options = IndexedReaderOptions::new();
                options.record_length_limit = Some(record_length_limit(file_len));
                if wanted.is_some() {
                    // Lets the reader skip chunks without these channels; messages are
                    // filtered again below, so an empty selection cannot mean "all".
                    options = options.include_topics(keep.values().cloned());
                }
                let reader = IndexedReader::new_with_options(summary, options)
                    .map_err(|e| format_error(&self.path, "bad MCAP index", e))?;
                Ok(Box::new(IndexedMessages {
                    path: self.path.clone(),
                    file,
                    file_len,
                    reader,
                    keep,
                    buf: Vec::new(),
                    done: false,
                }))
            }
            None => {
                let path = self.path.clone();
                let iter = linear_reader(&self.path)?.filter_map(move |m| match m {
                    Ok(m) => keep.contains_key(&m.channel.id).then(|| {
                        Ok(BagMessage {
                            topic: m.channel.topic.clone(),
                            log_time_ns: m.log_time,
                            data: m.data.into_owned(),
                        })
                    }),
                    Err(e) => Some(Err(format_error(&path, "cannot read MCAP", e))),
                });
                Ok(Box::new(iter))
            }
        }
    }
}

fn read_up_to(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match file.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

fn read_summary(file: &mut File, path: &Path, len: u64) -> Result<Option<mcap::Summary>, IoError> {
    // Summary records are never compressed: none can be longer than the file.
    let mut reader = SummaryReader::new_with_options(
        mcap::sans_io::SummaryReaderOptions::default()
            .with_file_size(len)
            .with_record_length_limit(usize::try_from(len).unwrap_or(usize::MAX)),
    );
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| format_error(path, "bad MCAP summary", e))? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = file
                    .read(reader.insert(n))
                    .map_err(|e| os_error(path, "cannot read", e))?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file
                    .seek(to)
                    .map_err(|e| os_error(path, "cannot seek", e))?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}

/// The longest record the readers accept from a file of `file_len` bytes: a record in the file
/// cannot be longer than the file, but one inside a compressed chunk can (a black frame
/// compresses a thousandfold), so the limit is the file's length or 256 MiB, whichever is
/// more. Without a limit the readers allocate whatever length a corrupt record declares
/// (fuzzing found 7.5e17 bytes: an abort).
fn record_length_limit(file_len: u64) -> usize {
    const LARGEST_MESSAGE: u64 = 256 << 20;
    usize::try_from(file_len.max(LARGEST_MESSAGE)).unwrap_or(usize::MAX)
}

fn linear_reader(path: &Path) -> Result<mcap::io::MessageReader<BufReader<File>>, IoError> {
    let file = File::open(path).map_err(|e| os_error(path, "cannot open", e))?;
    let len = file
        .metadata()
        .map_err(|e| os_error(path, "cannot stat", e))?
        .len();
    let options = mcap::sans_io::LinearReaderOptions::default()
        .with_record_length_limit(record_length_limit(len));
    Ok(mcap::io::MessageReader::new_with_options(
        BufReader::new(file),
        options,
    ))
}

fn check_encoding(path: &Path, channel: &mcap::Channel) -> Result<(), IoError> {
    if channel.message_encoding != "cdr" {
        return Err(IoError::BagUnsupported {
            path: path.to_path_buf(),
            what: "message encoding",
            got: format!("{} (topic {})", channel.message_encoding, channel.topic),
            expected: "cdr (ROS 2)",
        });
    }
    Ok(())
}

/// Adds a channel's topic, merging channels of the same topic (a file may repeat a topic with
/// other QoS metadata).
fn add_topic(topics: &mut Vec<BagTopic>, channel: &mcap::Channel, count: u64) {
    if let Some(t) = topics.iter_mut().find(|t| t.name == channel.topic) {
        t.message_count += count;
        return;
    }
    topics.push(BagTopic {
        name: channel.topic.clone(),
        type_name: channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default(),
        message_count: count,
        offered_qos_profiles: channel
            .metadata
            .get("offered_qos_profiles")
            .cloned()
            .unwrap_or_default(),
    });
}

/// Messages of an indexed MCAP, one chunk in memory at a time.
struct IndexedMessages {
    path: PathBuf,
    file: File,
    /// The file's length: a chunk index entry that points past it is refused before its
    /// length is allocated.
    file_len: u64,
    reader: IndexedReader,
    keep: HashMap<u16, String>,
    buf: Vec<u8>,
    done: bool,
}

impl IndexedMessages {
    fn next_message(&mut self) -> Result<Option<BagMessage>, IoError> {
        loop {
            let request = match self.reader.next_event() {
                None => return Ok(None),
                Some(Err(e)) => return Err(format_error(&self.path, "cannot read MCAP chunk", e)),
                Some(Ok(IndexedReadEvent::Message { header, data })) => {
                    match self.keep.get(&header.channel_id) {
                        Some(topic) => {
                            return Ok(Some(BagMessage {
                                topic: topic.clone(),
                                log_time_ns: header.log_time,
                                data: data.to_vec(),
                            }));
                        }
                        None => continue,
                    }
                }
                Some(Ok(IndexedReadEvent::ReadChunkRequest { offset, length })) => (offset, length),
            };
            let (offset, length) = request;
            // The chunk index comes from the file: a length it cannot hold is a corrupt index,
            // not an allocation to attempt.
            if offset.saturating_add(length as u64) > self.file_len {
                return Err(IoError::BagTruncated {
                    path: self.path.clone(),
                    message: format!(
                        "the chunk index points at {length} bytes from byte {offset}, past the \
                         end of the {}-byte file",
                        self.file_len
                    ),
                });
            }
            self.buf.resize(length, 0);
            self.file
                .seek(SeekFrom::Start(offset))
                .and_then(|_| self.file.read_exact(&mut self.buf))
                .map_err(|e| match e.kind() {
                    std::io::ErrorKind::UnexpectedEof => IoError::BagTruncated {
                        path: self.path.clone(),
                        message: format!("a chunk at byte {offset} of {length} bytes is cut off"),
                    },
                    _ => os_error(&self.path, "cannot read", e),
                })?;
            self.reader
                .insert_chunk_record_data(offset, &self.buf)
                .map_err(|e| format_error(&self.path, "bad MCAP chunk", e))?;
        }
    }
}

impl Iterator for IndexedMessages {
    type Item = Result<BagMessage, IoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let item = self.next_message().transpose();
        if !matches!(item, Some(Ok(_))) {
            self.done = true;
        }
        item
    }
}

/// Writes one MCAP file as rosbag2_storage_mcap does: profile `ros2`, `ros2msg` schemas,
/// `cdr` messages, zstd chunks, full summary and indexes.
pub(crate) struct McapSink {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<String, u16>,
    sequence: u32,
}

impl McapSink {
    pub fn create(path: &Path) -> Result<Self, IoError> {
        let file = File::create(path).map_err(|e| os_error(path, "cannot create", e))?;
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(format!("edam {}", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            // One compression thread: the recorder shares the machine with the pipeline.
            .compression_threads(0)
            .create(BufWriter::new(file))
            .map_err(|e| format_error(path, "cannot start MCAP", e))?;
        Ok(Self {
            path: path.to_path_buf(),
            writer,
            schemas: HashMap::new(),
            sequence: 0,
        })
    }

    /// Declares a channel and returns its id.
    pub fn add_channel(
        &mut self,
        topic: &str,
        type_name: &str,
        definition: &str,
        offered_qos_profiles: &str,
    ) -> Result<u16, IoError> {
        let schema_id = match self.schemas.get(type_name) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_schema(type_name, "ros2msg", definition.as_bytes())
                    .map_err(|e| format_error(&self.path, "cannot write schema", e))?;
                self.schemas.insert(type_name.to_string(), id);
                id
            }
        };
        let metadata = BTreeMap::from([(
            "offered_qos_profiles".to_string(),
            offered_qos_profiles.to_string(),
        )]);
        self.writer
            .add_channel(schema_id, topic, "cdr", &metadata)
            .map_err(|e| format_error(&self.path, "cannot write channel", e))
    }

    pub fn write(&mut self, channel_id: u16, log_time_ns: u64, data: &[u8]) -> Result<(), IoError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|e| format_error(&self.path, "cannot write message", e))
    }

    /// Writes rosbag2's copy of metadata.yaml into the file, the summary and the footer.
    pub fn finish(mut self, serialized_metadata: &str) -> Result<(), IoError> {
        let record = mcap::records::Metadata {
            name: "rosbag2".into(),
            metadata: BTreeMap::from([(
                "serialized_metadata".to_string(),
                serialized_metadata.to_string(),
            )]),
        };
        self.writer
            .write_metadata(&record)
            .map_err(|e| format_error(&self.path, "cannot write metadata record", e))?;
        self.writer
            .finish()
            .map_err(|e| format_error(&self.path, "cannot finish MCAP", e))?;
        let mut out = self.writer.into_inner();
        out.flush()
            .and_then(|_| out.get_ref().sync_all())
            .map_err(|e| os_error(&self.path, "cannot write", e))
    }
}
