//! The rosbag2 directory: `metadata.yaml` plus one MCAP file, written and read.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use memmap2::Mmap;

use crate::msg::RosMessage;
use crate::BagError;

/// The QoS rosbag2 records for a reliable, volatile publisher (Humble's YAML form; `ros2 bag
/// play` republishes with it).
const QOS: &str = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  avoid_ros_namespace_conventions: false";

/// A topic of a [`BagWriter`], typed by its message.
pub struct Topic<M> {
    index: usize,
    _msg: PhantomData<fn(&M)>,
}

impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<M> Copy for Topic<M> {}

struct TopicState {
    name: String,
    type_name: &'static str,
    channel: u16,
    count: u64,
}

/// Writes a ROS 2 bag: `create`, `add_topic` per topic, `write` per message, then `finish`
/// (which writes the MCAP summary and `metadata.yaml`; a bag not finished is incomplete).
pub struct BagWriter {
    dir: PathBuf,
    file_name: String,
    mcap_path: PathBuf,
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    schemas: BTreeMap<&'static str, u16>,
    topics: Vec<TopicState>,
    first: Option<u64>,
    last: u64,
    count: u64,
    /// One serialization buffer reused for every message.
    buf: Vec<u8>,
}

impl BagWriter {
    /// Create the bag directory `dir` (it must not exist, or be empty) and its MCAP file
    /// `<dir name>_0.mcap`, as `ros2 bag record -o dir` names it.
    pub fn create(dir: &Path) -> Result<Self, BagError> {
        let io = |error| BagError::Io {
            path: dir.to_path_buf(),
            error,
        };
        if dir.exists() {
            let empty = dir.is_dir() && std::fs::read_dir(dir).map_err(io)?.next().is_none();
            if !empty {
                return Err(BagError::Exists {
                    path: dir.to_path_buf(),
                });
            }
        }
        std::fs::create_dir_all(dir).map_err(io)?;
        let stem = dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|s| !s.is_empty() && s != "." && s != "..")
            .unwrap_or_else(|| "bag".into());
        let file_name = format!("{stem}_0.mcap");
        let mcap_path = dir.join(&file_name);
        let file = File::create(&mcap_path).map_err(|error| BagError::Io {
            path: mcap_path.clone(),
            error,
        })?;
        let opts = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("vservo vs-bag ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd));
        let mcap = opts
            .create(BufWriter::new(file))
            .map_err(|error| BagError::Mcap {
                path: mcap_path.clone(),
                error,
            })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            file_name,
            mcap_path,
            mcap: Some(mcap),
            schemas: BTreeMap::new(),
            topics: Vec::new(),
            first: None,
            last: 0,
            count: 0,
            buf: Vec::new(),
        })
    }

    /// The bag directory.
    pub fn path(&self) -> &Path {
        &self.dir
    }

    fn mcap_err(&self) -> impl Fn(mcap::McapError) -> BagError + '_ {
        |error| BagError::Mcap {
            path: self.mcap_path.clone(),
            error,
        }
    }

    /// Add a topic of message type `M` (its schema is written once per type).
    pub fn add_topic<M: RosMessage>(&mut self, name: &str) -> Result<Topic<M>, BagError> {
        let valid = name.starts_with('/')
            && name.len() > 1
            && !name.ends_with('/')
            && !name.contains("//")
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/');
        if !valid {
            return Err(BagError::TopicName {
                topic: name.to_string(),
            });
        }
        if let Some(i) = self.topics.iter().position(|t| t.name == name) {
            if self.topics[i].type_name != M::TYPE {
                return Err(BagError::TopicType {
                    topic: name.into(),
                    found: self.topics[i].type_name.into(),
                    expected: M::TYPE.into(),
                });
            }
            return Ok(Topic {
                index: i,
                _msg: PhantomData,
            });
        }
        let path = self.mcap_path.clone();
        let err = |error| BagError::Mcap {
            path: path.clone(),
            error,
        };
        let w = self.mcap.as_mut().ok_or(BagError::Finished)?;
        let schema = match self.schemas.get(M::TYPE) {
            Some(&id) => id,
            None => {
                let id = w
                    .add_schema(M::TYPE, "ros2msg", M::DEFINITION.as_bytes())
                    .map_err(err)?;
                self.schemas.insert(M::TYPE, id);
                id
            }
        };
        let meta = BTreeMap::from([("offered_qos_profiles".to_string(), QOS.to_string())]);
        let channel = w.add_channel(schema, name, "cdr", &meta).map_err(err)?;
        self.topics.push(TopicState {
            name: name.to_string(),
            type_name: M::TYPE,
            channel,
            count: 0,
        });
        Ok(Topic {
            index: self.topics.len() - 1,
            _msg: PhantomData,
        })
    }

    /// Write `msg` on `topic` at `log_time` (nanoseconds; the receive time `ros2 bag record`
    /// logs, here the header stamp).
    pub fn write<M: RosMessage>(
        &mut self,
        topic: Topic<M>,
        log_time: u64,
        msg: &M,
    ) -> Result<(), BagError> {
        let mut w = crate::cdr::CdrWriter::from_buffer(std::mem::take(&mut self.buf));
        msg.write(&mut w);
        let data = w.finish();
        let r = self.write_raw(topic.index, log_time, &data);
        self.buf = data;
        r
    }

    fn write_raw(&mut self, index: usize, log_time: u64, data: &[u8]) -> Result<(), BagError> {
        let t = &mut self.topics[index];
        let header = mcap::records::MessageHeader {
            channel_id: t.channel,
            sequence: t.count as u32,
            log_time,
            publish_time: log_time,
        };
        t.count += 1;
        self.first = Some(self.first.map_or(log_time, |f| f.min(log_time)));
        self.last = self.last.max(log_time);
        self.count += 1;
        let w = self.mcap.as_mut().ok_or(BagError::Finished)?;
        w.write_to_known_channel(&header, data)
            .map_err(|error| BagError::Mcap {
                path: self.mcap_path.clone(),
                error,
            })
    }

    /// Close the MCAP file (summary, index, footer) and write `metadata.yaml`; returns the
    /// bag directory.
    pub fn finish(mut self) -> Result<PathBuf, BagError> {
        let mut w = self.mcap.take().ok_or(BagError::Finished)?;
        w.finish().map_err(self.mcap_err())?;
        let mut file = w.into_inner();
        file.flush().map_err(|error| BagError::Io {
            path: self.mcap_path.clone(),
            error,
        })?;
        drop(file);
        let meta = self.metadata_yaml();
        let path = self.dir.join("metadata.yaml");
        std::fs::write(&path, meta).map_err(|error| BagError::Io { path, error })?;
        Ok(self.dir.clone())
    }

    /// rosbag2's bag information, version 5 (what Humble writes; Iron and Jazzy read it).
    fn metadata_yaml(&self) -> String {
        let start = self.first.unwrap_or(0);
        let duration = self.last.saturating_sub(start);
        let mut s = String::new();
        s.push_str("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n");
        s.push_str(&format!(
            "  duration:\n    nanoseconds: {duration}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n  message_count: {}\n",
            self.count
        ));
        s.push_str("  topics_with_message_count:\n");
        for t in &self.topics {
            s.push_str(&format!(
                "    - topic_metadata:\n        name: {}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles: {}\n      message_count: {}\n",
                t.name,
                t.type_name,
                yaml_quoted(QOS),
                t.count
            ));
        }
        s.push_str("  compression_format: \"\"\n  compression_mode: \"\"\n");
        s.push_str(&format!(
            "  relative_file_paths:\n    - {}\n  files:\n    - path: {}\n      starting_time:\n        nanoseconds_since_epoch: {start}\n      duration:\n        nanoseconds: {duration}\n      message_count: {}\n",
            self.file_name, self.file_name, self.count
        ));
        s
    }
}

/// A YAML double-quoted scalar.
fn yaml_quoted(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 8);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// A topic of a bag being read.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TopicInfo {
    pub name: String,
    /// The schema name, e.g. `sensor_msgs/msg/Image`.
    pub type_name: String,
    /// `cdr` in every ROS 2 bag.
    pub encoding: String,
    /// Messages on it (from the MCAP statistics; None when the file has none).
    pub count: Option<u64>,
}

/// One message as stored: its times (nanoseconds) and CDR bytes.
#[derive(Clone, Debug)]
pub struct BagMessage<'a> {
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Cow<'a, [u8]>,
}

/// Reads a ROS 2 bag directory (its `metadata.yaml` names the MCAP files) or one `.mcap`
/// file; chunked or not, zstd, lz4 or uncompressed.
pub struct BagReader {
    path: PathBuf,
    files: Vec<(PathBuf, Mmap)>,
    topics: Vec<TopicInfo>,
}

impl BagReader {
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let not_a_bag = |why: String| BagError::NotABag {
            path: path.to_path_buf(),
            why,
        };
        let files: Vec<PathBuf> = if path.is_dir() {
            let meta = path.join("metadata.yaml");
            let text = std::fs::read_to_string(&meta).map_err(|e| {
                not_a_bag(format!(
                    "no readable metadata.yaml ({e}); a ROS 2 bag is the directory `ros2 bag record` writes"
                ))
            })?;
            match yaml_value(&text, "storage_identifier").as_deref() {
                Some("mcap") | None => {}
                Some(other) => {
                    return Err(not_a_bag(format!(
                        "its storage is {other:?}; only mcap is read (`ros2 bag convert` turns a sqlite3 bag into mcap)"
                    )))
                }
            }
            let mut files: Vec<PathBuf> = yaml_list(&text, "relative_file_paths")
                .into_iter()
                .map(|f| {
                    // rosbag2 records paths relative to the bag (older versions with its name).
                    let name = Path::new(&f).file_name().map(PathBuf::from);
                    path.join(name.unwrap_or_else(|| PathBuf::from(&f)))
                })
                .collect();
            if files.is_empty() {
                files = std::fs::read_dir(path)
                    .map_err(|error| BagError::Io {
                        path: path.to_path_buf(),
                        error,
                    })?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                    .collect();
                files.sort();
            }
            if files.is_empty() {
                return Err(not_a_bag("metadata.yaml names no MCAP file".into()));
            }
            if let Some(missing) = files.iter().find(|f| !f.is_file()) {
                return Err(not_a_bag(format!(
                    "its file {} is missing",
                    missing.display()
                )));
            }
            files
        } else if path.is_file() {
            vec![path.to_path_buf()]
        } else {
            return Err(BagError::Io {
                path: path.to_path_buf(),
                error: std::io::Error::new(std::io::ErrorKind::NotFound, "no such bag"),
            });
        };
        let mut maps = Vec::with_capacity(files.len());
        for f in files {
            let io = |error| BagError::Io {
                path: f.clone(),
                error,
            };
            let file = File::open(&f).map_err(io)?;
            // SAFETY: the bag is opened read-only; as with every memory-mapped reader, a
            // process truncating the file while it is read is outside this API's contract.
            let map = unsafe { Mmap::map(&file) }.map_err(io)?;
            if !map.starts_with(mcap::MAGIC) {
                return Err(BagError::NotABag {
                    path: f.clone(),
                    why: "not an MCAP file (no MCAP magic at its start)".into(),
                });
            }
            maps.push((f, map));
        }
        let topics = read_topics(&maps)?;
        Ok(Self {
            path: path.to_path_buf(),
            files: maps,
            topics,
        })
    }

    /// The bag's path as opened.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every topic, in channel order.
    pub fn topics(&self) -> &[TopicInfo] {
        &self.topics
    }

    /// The topic `name`, or an error listing the bag's topics.
    pub fn topic(&self, name: &str) -> Result<&TopicInfo, BagError> {
        self.topics
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| BagError::UnknownTopic {
                path: self.path.clone(),
                topic: name.into(),
                available: if self.topics.is_empty() {
                    "none".into()
                } else {
                    self.topics
                        .iter()
                        .map(|t| format!("{} ({})", t.name, t.type_name))
                        .collect::<Vec<_>>()
                        .join(", ")
                },
            })
    }

    /// The messages on `topic` in file order (the order they were recorded).
    pub fn messages<'a>(
        &'a self,
        topic: &str,
    ) -> Result<impl Iterator<Item = Result<BagMessage<'a>, BagError>> + 'a, BagError> {
        let info = self.topic(topic)?;
        if info.encoding != "cdr" {
            return Err(BagError::Serialization {
                topic: topic.into(),
                encoding: info.encoding.clone(),
            });
        }
        let topic = topic.to_string();
        let streams = self.files.iter().map(|(p, map)| {
            mcap::MessageStream::new(map).map_err(|error| BagError::Mcap {
                path: p.clone(),
                error,
            })
        });
        let mut out: Vec<Box<dyn Iterator<Item = Result<BagMessage<'a>, BagError>> + 'a>> =
            Vec::new();
        for ((p, _), s) in self.files.iter().zip(streams) {
            let s = s?;
            let topic = topic.clone();
            out.push(Box::new(s.filter_map(move |m| match m {
                Ok(m) if m.channel.topic == topic => Some(Ok(BagMessage {
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                    data: m.data,
                })),
                Ok(_) => None,
                Err(error) => Some(Err(BagError::Mcap {
                    path: p.clone(),
                    error,
                })),
            })));
        }
        Ok(out.into_iter().flatten())
    }

    /// The messages on `topic`, decoded as `M` (the topic's type must be `M`'s), with their
    /// log times.
    pub fn read<'a, M: RosMessage + 'a>(
        &'a self,
        topic: &str,
    ) -> Result<impl Iterator<Item = Result<(u64, M), BagError>> + 'a, BagError> {
        let info = self.topic(topic)?;
        if info.type_name != M::TYPE {
            return Err(BagError::TopicType {
                topic: topic.into(),
                found: info.type_name.clone(),
                expected: M::TYPE.into(),
            });
        }
        let name = topic.to_string();
        Ok(self.messages(topic)?.enumerate().map(move |(index, m)| {
            let m = m?;
            let msg = M::from_cdr(&m.data).map_err(|error| BagError::Decode {
                topic: name.clone(),
                index,
                error,
            })?;
            Ok((m.log_time, msg))
        }))
    }
}

/// The topics of the files: from each summary (channels and message counts), else a scan.
fn read_topics(files: &[(PathBuf, Mmap)]) -> Result<Vec<TopicInfo>, BagError> {
    let mut topics: Vec<TopicInfo> = Vec::new();
    let mut add = |name: &str, type_name: String, encoding: &str, count: Option<u64>| match topics
        .iter_mut()
        .find(|t| t.name == name)
    {
        Some(t) => t.count = t.count.zip(count).map(|(a, b)| a + b),
        None => topics.push(TopicInfo {
            name: name.into(),
            type_name,
            encoding: encoding.into(),
            count,
        }),
    };
    for (p, map) in files {
        let err = |error| BagError::Mcap {
            path: p.clone(),
            error,
        };
        match mcap::Summary::read(map).map_err(err)? {
            Some(summary) => {
                let mut chans: Vec<_> = summary.channels.values().collect();
                chans.sort_by_key(|c| c.id);
                for c in chans {
                    let count = summary
                        .stats
                        .as_ref()
                        .map(|s| s.channel_message_counts.get(&c.id).copied().unwrap_or(0));
                    let ty = c.schema.as_ref().map_or(String::new(), |s| s.name.clone());
                    add(&c.topic, ty, &c.message_encoding, count);
                }
            }
            None => {
                // A file without a summary (a recording cut short): count by scanning.
                let mut seen: Vec<(String, String, String, u64)> = Vec::new();
                for m in mcap::MessageStream::new(map).map_err(err)? {
                    let m = m.map_err(err)?;
                    match seen.iter_mut().find(|s| s.0 == m.channel.topic) {
                        Some(s) => s.3 += 1,
                        None => seen.push((
                            m.channel.topic.clone(),
                            m.channel
                                .schema
                                .as_ref()
                                .map_or(String::new(), |s| s.name.clone()),
                            m.channel.message_encoding.clone(),
                            1,
                        )),
                    }
                }
                for (name, ty, enc, n) in seen {
                    add(&name, ty, &enc, Some(n));
                }
            }
        }
    }
    Ok(topics)
}

/// The scalar of `key:` anywhere in a small YAML document (rosbag2's metadata is flat enough).
fn yaml_value(text: &str, key: &str) -> Option<String> {
    text.lines().find_map(|l| {
        let rest = l.trim_start().strip_prefix(key)?.strip_prefix(':')?;
        let v = rest.trim().trim_matches(|c| c == '"' || c == '\'');
        Some(v.to_string())
    })
}

/// The items of the block list under `key:`.
fn yaml_list(text: &str, key: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut indent = None;
    for l in text.lines() {
        let t = l.trim_start();
        let ind = l.len() - t.len();
        match indent {
            None => {
                if t.strip_prefix(key).is_some_and(|r| r.trim() == ":") {
                    indent = Some(ind);
                }
            }
            Some(k) => {
                if let Some(item) = t.strip_prefix("- ").filter(|_| ind >= k) {
                    out.push(
                        item.trim()
                            .trim_matches(|c| c == '"' || c == '\'')
                            .to_string(),
                    );
                } else if !t.is_empty() {
                    break;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaml_lists_in_both_indentations() {
        let a = "x:\n  relative_file_paths:\n  - a_0.mcap\n  - b.mcap\n  starting_time: 1\n";
        assert_eq!(yaml_list(a, "relative_file_paths"), ["a_0.mcap", "b.mcap"]);
        let b = "  relative_file_paths:\n    - \"a_0.mcap\"\n  files:\n    - path: a_0.mcap\n";
        assert_eq!(yaml_list(b, "relative_file_paths"), ["a_0.mcap"]);
        let c = "a:\n  storage_identifier: 'mcap'\n";
        assert_eq!(yaml_value(c, "storage_identifier").as_deref(), Some("mcap"));
    }
}
