//! sqlite3 storage (`.db3`, rosbag2's default up to Humble). Messages are listed in log-time
//! order as (id, topic, time) triples, 24 bytes each, and their data fetched one row at a
//! time, so a large bag is never in memory.

use rusqlite::{Connection, OpenFlags, OptionalExtension};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::{BagMessage, BagTopic};
use crate::io::IoError;

/// First 16 bytes of every SQLite database.
pub(crate) const MAGIC: &[u8; 16] = b"SQLite format 3\0";

fn db_error(path: &Path, what: &str, e: rusqlite::Error) -> IoError {
    IoError::Format {
        path: path.to_path_buf(),
        message: format!("{what}: {e}"),
    }
}

fn open_db(path: &Path) -> Result<Connection, IoError> {
    Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| db_error(path, "cannot open the sqlite3 database", e))
}

/// An opened `.db3` file.
pub(crate) struct SqliteFile {
    path: PathBuf,
    /// rosbag2 topic id to name.
    topic_ids: HashMap<i64, String>,
    pub topics: Vec<BagTopic>,
    pub start_time_ns: Option<u64>,
    pub end_time_ns: Option<u64>,
}

fn time_ns(path: &Path, t: i64) -> Result<u64, IoError> {
    u64::try_from(t).map_err(|_| IoError::Format {
        path: path.to_path_buf(),
        message: format!("message timestamp {t} is negative"),
    })
}

impl SqliteFile {
    pub fn open(path: &Path) -> Result<Self, IoError> {
        let db = open_db(path)?;
        let has_table = |name: &str| -> Result<bool, IoError> {
            db.query_row(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?1",
                [name],
                |_| Ok(()),
            )
            .optional()
            .map(|r| r.is_some())
            .map_err(|e| db_error(path, "cannot read the schema", e))
        };
        for table in ["topics", "messages"] {
            if !has_table(table)? {
                return Err(IoError::NotABag {
                    path: path.to_path_buf(),
                    message: format!("an SQLite database without rosbag2's '{table}' table"),
                });
            }
        }
        let columns: Vec<String> = db
            .prepare("SELECT name FROM pragma_table_info('topics')")
            .and_then(|mut s| {
                s.query_map([], |r| r.get::<_, String>(0))?
                    .collect::<Result<Vec<_>, _>>()
            })
            .map_err(|e| db_error(path, "cannot read the topics table", e))?;
        // Bags from before Foxy have no QoS column.
        let qos_column = if columns.iter().any(|c| c == "offered_qos_profiles") {
            "offered_qos_profiles"
        } else {
            "''"
        };
        let mut counts: HashMap<i64, (u64, i64, i64)> = HashMap::new();
        {
            let mut stmt = db
                .prepare(
                    "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages \
                     GROUP BY topic_id",
                )
                .map_err(|e| db_error(path, "cannot count messages", e))?;
            let rows = stmt
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                        r.get::<_, i64>(3)?,
                    ))
                })
                .map_err(|e| db_error(path, "cannot count messages", e))?;
            for row in rows {
                let (id, n, lo, hi) =
                    row.map_err(|e| db_error(path, "cannot count messages", e))?;
                counts.insert(id, (n.max(0) as u64, lo, hi));
            }
        }
        let mut topic_ids = HashMap::new();
        let mut topics = Vec::new();
        {
            let sql = format!(
                "SELECT id, name, type, serialization_format, {qos_column} FROM topics ORDER BY id"
            );
            let mut stmt = db
                .prepare(&sql)
                .map_err(|e| db_error(path, "cannot read the topics table", e))?;
            let rows = stmt
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, String>(3)?,
                        r.get::<_, Option<String>>(4)?,
                    ))
                })
                .map_err(|e| db_error(path, "cannot read the topics table", e))?;
            for row in rows {
                let (id, name, type_name, format, qos) =
                    row.map_err(|e| db_error(path, "cannot read the topics table", e))?;
                if format != "cdr" {
                    return Err(IoError::BagUnsupported {
                        path: path.to_path_buf(),
                        what: "serialization_format",
                        got: format!("{format} (topic {name})"),
                        expected: "cdr",
                    });
                }
                topic_ids.insert(id, name.clone());
                topics.push(BagTopic {
                    name,
                    type_name,
                    message_count: counts.get(&id).map_or(0, |c| c.0),
                    offered_qos_profiles: qos.unwrap_or_default(),
                });
            }
        }
        let start = counts.values().map(|c| c.1).min();
        let end = counts.values().map(|c| c.2).max();
        Ok(Self {
            path: path.to_path_buf(),
            topic_ids,
            topics,
            start_time_ns: start.map(|t| time_ns(path, t)).transpose()?,
            end_time_ns: end.map(|t| time_ns(path, t)).transpose()?,
        })
    }

    /// The messages of the wanted topics (all if `None`) in log-time order (ties by insertion).
    pub fn messages(
        &self,
        wanted: Option<&HashSet<String>>,
    ) -> Result<Box<dyn Iterator<Item = Result<BagMessage, IoError>>>, IoError> {
        let keep: HashMap<i64, String> = self
            .topic_ids
            .iter()
            .filter(|(_, name)| wanted.is_none_or(|w| w.contains(*name)))
            .map(|(id, name)| (*id, name.clone()))
            .collect();
        if keep.is_empty() {
            return Ok(Box::new(std::iter::empty()));
        }
        let db = open_db(&self.path)?;
        let mut order = Vec::new();
        {
            let mut stmt = db
                .prepare("SELECT id, topic_id, timestamp FROM messages ORDER BY timestamp, id")
                .map_err(|e| db_error(&self.path, "cannot list messages", e))?;
            let rows = stmt
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                    ))
                })
                .map_err(|e| db_error(&self.path, "cannot list messages", e))?;
            for row in rows {
                let (id, topic_id, t) =
                    row.map_err(|e| db_error(&self.path, "cannot list messages", e))?;
                if keep.contains_key(&topic_id) {
                    order.push((id, topic_id, time_ns(&self.path, t)?));
                }
            }
        }
        Ok(Box::new(SqliteMessages {
            path: self.path.clone(),
            db,
            keep,
            order: order.into_iter(),
            done: false,
        }))
    }
}

struct SqliteMessages {
    path: PathBuf,
    db: Connection,
    keep: HashMap<i64, String>,
    order: std::vec::IntoIter<(i64, i64, u64)>,
    done: bool,
}

impl SqliteMessages {
    fn fetch(&self, id: i64, topic_id: i64, t: u64) -> Result<BagMessage, IoError> {
        let mut stmt = self
            .db
            .prepare_cached("SELECT data FROM messages WHERE id = ?1")
            .map_err(|e| db_error(&self.path, "cannot read a message", e))?;
        let data: Vec<u8> = stmt
            .query_row([id], |r| r.get(0))
            .map_err(|e| db_error(&self.path, &format!("cannot read message {id}"), e))?;
        Ok(BagMessage {
            topic: self.keep.get(&topic_id).cloned().unwrap_or_default(),
            log_time_ns: t,
            data,
        })
    }
}

impl Iterator for SqliteMessages {
    type Item = Result<BagMessage, IoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let (id, topic_id, t) = self.order.next()?;
        let item = self.fetch(id, topic_id, t);
        self.done = item.is_err();
        Some(item)
    }
}
