//! The mcap recorder and its reader.
//!
//! Every ipc message is written twice: on its raw channel (topic = the iceoryx2 service name,
//! encoding [`RAW_ENCODING`], packed little-endian fields; see [`codec`]) from which replay recovers
//! it bit-identically, and, for the ones Foxglove can draw, on a `foxglove/*` channel as JSON with
//! Foxglove's official JSON Schema (see [`foxglove`]). The mcap publish time of both is the
//! message's `header.stamp_ns` (simulated time under `--sim`, the monotonic clock on the robot),
//! and so is the log time, except that a channel's log time never goes back: the messages of
//! several publishers on one topic (`sonic/health`) can reach the recorder a little out of order,
//! and such a message is logged at its channel's latest log time.
//!
//! Durability: chunks are zstd-compressed in memory and reach the file whole, and the file is
//! flushed to the kernel as soon as a chunk has been written; a chunk is also closed early once
//! `flush_interval_s` of log time has passed. A process killed with SIGKILL therefore leaves a file
//! whose every complete chunk is readable ([`read_log`] stops cleanly at the cut); only the open
//! chunk (at most `chunk_bytes` of messages, at most `flush_interval_s` of log time) is lost.
//! [`Recorder::finish`] writes the summary and footer. `sync: true` adds an fsync after each chunk
//! for power loss.
//!
//! Rotation: once the bytes written to a file reach `max_file_bytes`, it is finished and
//! `base_name-0001.mcap`, `base_name-0002.mcap`, ... follow `base_name.mcap`; each is a complete
//! mcap with all schemas and channels. A file is at most `max_file_bytes` plus one chunk plus its
//! summary.

pub mod codec;
pub mod foxglove;
pub mod node;
mod reader;

use std::any::Any;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, McapError, WriteOptions};
use serde::Deserialize;

pub use codec::{DecodeError, Kind, LoggedMessage, RAW_ENCODING, RAW_SCHEMA_ENCODING, Record};
pub use foxglove::LogLevel;
pub use reader::{
    LogReader, ReadError, RecoverError, Recovered, log_files, read_log, read_metadata, recover,
};

use sonic_ipc::{Decision, Detections, Odometry, Predictions, Scan, Tracks};

/// Recorder settings (`[recorder]` in `sonicd.toml`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderConfig {
    /// A file is finished and the next one opened once this many bytes are written to it.
    pub max_file_bytes: u64,
    /// Target uncompressed size of a chunk; also the most a SIGKILL can lose.
    pub chunk_bytes: u64,
    /// Log time after which an open chunk is closed and flushed even if not full (bounds what a
    /// SIGKILL loses at low message rates).
    pub flush_interval_s: f64,
    /// zstd level (0 = zstd's default, 3).
    pub compression_level: u32,
    /// zstd worker threads (0 = compress on the recorder's thread, which suits a 2-core robot).
    pub compression_threads: u32,
    /// Also write the `foxglove/*` channels.
    pub foxglove: bool,
    /// fsync the file after every chunk (survives power loss, costs a disk round trip per chunk).
    pub sync: bool,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            max_file_bytes: 512 * 1024 * 1024,
            chunk_bytes: 1024 * 1024,
            flush_interval_s: 1.0,
            compression_level: 0,
            compression_threads: 0,
            foxglove: true,
            sync: false,
        }
    }
}

impl RecorderConfig {
    /// Checks the values, naming the first bad one.
    pub fn validate(&self) -> Result<(), RecordError> {
        let bad = |field: &'static str, why: String| Err(RecordError::Config { field, why });
        if self.chunk_bytes == 0 {
            return bad("chunk_bytes", "must be positive".into());
        }
        if self.max_file_bytes < self.chunk_bytes {
            return bad(
                "max_file_bytes",
                format!(
                    "{} is below chunk_bytes = {}",
                    self.max_file_bytes, self.chunk_bytes
                ),
            );
        }
        if !(self.flush_interval_s.is_finite() && self.flush_interval_s > 0.0) {
            return bad(
                "flush_interval_s",
                format!("{} is not a positive duration", self.flush_interval_s),
            );
        }
        if self.compression_level > 22 {
            return bad(
                "compression_level",
                format!("{} is above zstd's maximum, 22", self.compression_level),
            );
        }
        Ok(())
    }
}

/// A recorder failure, naming the file and, where there is one, the channel.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A bad [`RecorderConfig`] value.
    #[error("recorder config: `{field}` {why}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        why: String,
    },
    /// An I/O failure on a log file.
    #[error("{}: {action}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The cause.
        source: io::Error,
    },
    /// The mcap writer failed (most often an I/O error underneath).
    #[error("{}: mcap {action} on `{channel}`: {source}", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The channel concerned (`-` for the whole file).
        channel: &'static str,
        /// The cause.
        source: McapError,
    },
    /// A Foxglove rendering failed to serialise (a bug, not a data problem).
    #[error("{}: rendering `{channel}` as JSON: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The channel.
        channel: &'static str,
        /// The cause.
        source: serde_json::Error,
    },
    /// An earlier failure left no open file; nothing more can be recorded.
    #[error("{}: the recorder stopped after an earlier error", path.display())]
    Closed {
        /// The last file.
        path: PathBuf,
    },
}

/// What a finished recording wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordSummary {
    /// The files, in order.
    pub files: Vec<PathBuf>,
    /// mcap messages written, all channels together.
    pub messages: u64,
    /// Bytes written, all files together.
    pub bytes: u64,
}

/// The file under the mcap writer: a buffered file that counts what it has written. The recorder
/// holds a second handle to flush it when a chunk has gone out, which the mcap writer does not do
/// on its own.
#[derive(Clone)]
struct Sink(Arc<Mutex<SinkState>>);

struct SinkState {
    file: BufWriter<File>,
    /// Bytes passed to `file` so far.
    written: u64,
}

impl Sink {
    fn lock(&self) -> MutexGuard<'_, SinkState> {
        // Only the recorder's thread touches the sink, so poisoning means a panic there already;
        // the byte count is still right.
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let mut s = self.lock();
        let n = s.file.write(buf)?;
        s.written += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.lock().file.flush()
    }
}

/// The writer only asks where it is: chunks are buffered in memory (`disable_seeking`), so nothing
/// is patched in place and the file only ever grows by whole records.
impl Seek for Sink {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        let written = self.lock().written;
        match pos {
            SeekFrom::Current(0) | SeekFrom::End(0) => Ok(written),
            SeekFrom::Start(p) if p == written => Ok(written),
            _ => Err(io::Error::new(
                io::ErrorKind::Unsupported,
                "the recorder's sink is append-only",
            )),
        }
    }
}

/// Channel ids of one file.
struct Channels {
    raw: [u16; Kind::ALL.len()],
    /// Parallel to [`foxglove::ALL`].
    fox: [u16; foxglove::ALL.len()],
}

/// One open file.
struct OpenFile {
    path: PathBuf,
    writer: mcap::Writer<Sink>,
    sink: Sink,
    channels: Channels,
    /// `sink.written` when the file was last flushed to the kernel.
    flushed_at: u64,
    /// Log time of the last flush (`None` until the first message, so that the first chunk is
    /// not closed at once because the clock does not start at 0).
    flushed_log_ns: Option<u64>,
    /// The latest log time of each channel, by channel id.
    channel_log_ns: Vec<u64>,
}

/// Writes the ipc messages to rotating mcap files; see the module documentation.
///
/// It is meant to run on its own thread, fed from the subscribers; it allocates per message (the
/// JSON renderings) but reuses its buffers.
pub struct Recorder {
    dir: PathBuf,
    base_name: String,
    config: RecorderConfig,
    file: Option<OpenFile>,
    files: Vec<PathBuf>,
    /// Bytes of the files already finished.
    finished_bytes: u64,
    messages: u64,
    raw_buf: Vec<u8>,
    json_buf: Vec<u8>,
    /// The second message of an odometry update (`base_link` -> `laser`).
    json_extra: Vec<u8>,
    /// Sequence of the log channel.
    log_seq: u64,
    /// Where the robot is, for drawing the decision from it.
    robot_m: [f32; 2],
    /// Metadata records every file of the recording carries.
    metadata: Vec<Metadata>,
}

const FOX_SCAN: usize = 0;
const FOX_TF: usize = 1;
const FOX_DETECTIONS: usize = 2;
const FOX_TRACKS: usize = 3;
const FOX_PREDICTIONS: usize = 4;
const FOX_DECISION: usize = 5;
const FOX_LOG: usize = 6;

impl Recorder {
    /// Creates `dir` if needed and opens `dir/base_name.mcap` (replacing any file of that name).
    pub fn create(
        dir: impl AsRef<Path>,
        base_name: &str,
        config: RecorderConfig,
    ) -> Result<Self, RecordError> {
        config.validate()?;
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(|source| RecordError::Io {
            path: dir.clone(),
            action: "creating the log directory",
            source,
        })?;
        let mut rec = Self {
            dir,
            base_name: base_name.to_owned(),
            config,
            file: None,
            files: Vec::new(),
            finished_bytes: 0,
            messages: 0,
            raw_buf: Vec::with_capacity(32 * 1024),
            json_buf: Vec::with_capacity(64 * 1024),
            json_extra: Vec::with_capacity(256),
            log_seq: 0,
            robot_m: [0.0; 2],
            metadata: Vec::new(),
        };
        rec.open_next()?;
        Ok(rec)
    }

    /// The path of file number `index` of a recording (0 = `base_name.mcap`).
    pub fn file_path(dir: &Path, base_name: &str, index: usize) -> PathBuf {
        if index == 0 {
            dir.join(format!("{base_name}.mcap"))
        } else {
            dir.join(format!("{base_name}-{index:04}.mcap"))
        }
    }

    /// The file being written.
    pub fn current_path(&self) -> &Path {
        self.files
            .last()
            .map_or(self.dir.as_path(), |p| p.as_path())
    }

    /// Every file of this recording so far, in order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// mcap messages written so far, all channels together.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn open_next(&mut self) -> Result<(), RecordError> {
        let path = Self::file_path(&self.dir, &self.base_name, self.files.len());
        self.files.push(path.clone());
        let file = File::create(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            action: "creating",
            source,
        })?;
        let sink = Sink(Arc::new(Mutex::new(SinkState {
            file: BufWriter::with_capacity(256 * 1024, file),
            written: 0,
        })));
        let mcap_err = |action, channel| {
            let path = path.clone();
            move |source| RecordError::Mcap {
                path,
                action,
                channel,
                source,
            }
        };
        let mut writer = WriteOptions::new()
            .profile("")
            .library(concat!("sonicd ", env!("CARGO_PKG_VERSION")))
            .compression(Some(Compression::Zstd))
            .compression_level(self.config.compression_level)
            .compression_threads(self.config.compression_threads)
            .chunk_size(Some(self.config.chunk_bytes))
            .disable_seeking(true)
            .create(sink.clone())
            .map_err(mcap_err("starting the file", "-"))?;
        let none = BTreeMap::new();
        let mut raw = [0u16; Kind::ALL.len()];
        for (id, kind) in raw.iter_mut().zip(Kind::ALL) {
            let schema = writer
                .add_schema(
                    kind.type_name(),
                    RAW_SCHEMA_ENCODING,
                    kind.layout().as_bytes(),
                )
                .map_err(mcap_err("adding the schema", kind.topic()))?;
            *id = writer
                .add_channel(schema, kind.topic(), RAW_ENCODING, &none)
                .map_err(mcap_err("adding the channel", kind.topic()))?;
        }
        let mut fox = [0u16; foxglove::ALL.len()];
        for (i, (id, ch)) in fox.iter_mut().zip(foxglove::ALL).enumerate() {
            if self.config.foxglove || i == FOX_LOG {
                // The writer deduplicates identical schemas, so SceneUpdate is stored once.
                let schema = writer
                    .add_schema(ch.schema_name, "jsonschema", ch.schema.as_bytes())
                    .map_err(mcap_err("adding the schema", ch.topic))?;
                *id = writer
                    .add_channel(schema, ch.topic, "json", &none)
                    .map_err(mcap_err("adding the channel", ch.topic))?;
            }
        }
        for m in &self.metadata {
            writer
                .write_metadata(m)
                .map_err(mcap_err("writing the metadata", "-"))?;
        }
        tracing::debug!(path = %path.display(), "recording");
        self.file = Some(OpenFile {
            path,
            writer,
            sink,
            channels: Channels { raw, fox },
            flushed_at: 0,
            flushed_log_ns: None,
            channel_log_ns: vec![0; usize::from(raw.iter().chain(&fox).max().map_or(0, |m| m + 1))],
        });
        Ok(())
    }

    /// Adds a metadata record (`name` and its key-value pairs) to the file being written and to
    /// every file rotation opens after it, so that each file of a recording describes its run.
    /// Added before the first message, it lies at the start of the file, where
    /// [`read_metadata`] finds it at once.
    pub fn add_metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), RecordError> {
        let m = Metadata {
            name: name.to_owned(),
            metadata: entries,
        };
        let file = self.file.as_mut().ok_or_else(|| closed(&self.files))?;
        file.writer
            .write_metadata(&m)
            .map_err(|source| RecordError::Mcap {
                path: file.path.clone(),
                action: "writing the metadata",
                channel: "-",
                source,
            })?;
        self.metadata.push(m);
        Ok(())
    }

    /// Records one ipc message: its raw channel, then its Foxglove rendering if it has one. The
    /// messages of one call always land in the same file.
    pub fn record<M: Record>(&mut self, msg: &M) -> Result<(), RecordError> {
        let h = *msg.header();
        self.raw_buf.clear();
        msg.encode(&mut self.raw_buf);
        let fox = if self.config.foxglove {
            self.render(msg)?
        } else {
            None
        };
        let file = self.file.as_mut().ok_or_else(|| closed(&self.files))?;
        let kind = M::KIND;
        let id = file.channels.raw[kind as usize];
        put(file, id, kind.topic(), h.seq, h.stamp_ns, &self.raw_buf)?;
        let mut written = 1;
        if let Some(i) = fox {
            let (id, topic) = (file.channels.fox[i], foxglove::ALL[i].topic);
            put(file, id, topic, h.seq, h.stamp_ns, &self.json_buf)?;
            written += 1;
            if i == FOX_TF {
                put(file, id, topic, h.seq, h.stamp_ns, &self.json_extra)?;
                written += 1;
            }
        }
        self.messages += written;
        self.after_write(h.stamp_ns)
    }

    /// Records a message read back from a log (replay re-recording its run).
    pub fn record_logged(&mut self, msg: &LoggedMessage) -> Result<(), RecordError> {
        match msg {
            LoggedMessage::Scan(m) => self.record(&**m),
            LoggedMessage::Odometry(m) => self.record(m),
            LoggedMessage::Detections(m) => self.record(&**m),
            LoggedMessage::Tracks(m) => self.record(&**m),
            LoggedMessage::Predictions(m) => self.record(&**m),
            LoggedMessage::Decision(m) => self.record(m),
            LoggedMessage::Wheels(m) => self.record(m),
            LoggedMessage::Command(m) => self.record(m),
            LoggedMessage::Health(m) => self.record(&**m),
            LoggedMessage::Clock(m) => self.record(m),
        }
    }

    /// Renders the Foxglove message for `msg` into `json_buf` (odometry: the base transform there
    /// and the laser transform in `json_extra`) and says on which Foxglove channel, if any.
    fn render(&mut self, msg: &dyn Any) -> Result<Option<usize>, RecordError> {
        let buf = &mut self.json_buf;
        buf.clear();
        let (channel, result) = if let Some(m) = msg.downcast_ref::<Scan>() {
            (FOX_SCAN, foxglove::laser_scan(m, buf))
        } else if let Some(m) = msg.downcast_ref::<Odometry>() {
            self.robot_m = m.pos_m;
            self.json_extra.clear();
            let r = foxglove::base_transform(m, buf)
                .and_then(|()| foxglove::laser_transform(m.header.stamp_ns, &mut self.json_extra));
            (FOX_TF, r)
        } else if let Some(m) = msg.downcast_ref::<Detections>() {
            (FOX_DETECTIONS, foxglove::detections(m, buf))
        } else if let Some(m) = msg.downcast_ref::<Tracks>() {
            (FOX_TRACKS, foxglove::tracks(m, buf))
        } else if let Some(m) = msg.downcast_ref::<Predictions>() {
            (FOX_PREDICTIONS, foxglove::predictions(m, buf))
        } else if let Some(m) = msg.downcast_ref::<Decision>() {
            (FOX_DECISION, foxglove::decision(m, self.robot_m, buf))
        } else {
            return Ok(None);
        };
        result.map_err(|source| RecordError::Json {
            path: self.current_path().to_path_buf(),
            channel: foxglove::ALL[channel].topic,
            source,
        })?;
        Ok(Some(channel))
    }

    /// Writes a `foxglove.Log` entry (supervisor faults, mode changes, start and stop) at
    /// `stamp_ns` on the ipc clock. The log channel is written even with `foxglove = false`:
    /// faults belong in every log.
    pub fn log(
        &mut self,
        level: LogLevel,
        name: &str,
        message: &str,
        stamp_ns: u64,
    ) -> Result<(), RecordError> {
        let topic = foxglove::LOG_CHANNEL.topic;
        self.json_buf.clear();
        foxglove::log(level, name, message, stamp_ns, &mut self.json_buf).map_err(|source| {
            RecordError::Json {
                path: self.current_path().to_path_buf(),
                channel: topic,
                source,
            }
        })?;
        let file = self.file.as_mut().ok_or_else(|| closed(&self.files))?;
        let seq = self.log_seq;
        self.log_seq += 1;
        put(
            file,
            file.channels.fox[FOX_LOG],
            topic,
            seq,
            stamp_ns,
            &self.json_buf,
        )?;
        self.messages += 1;
        self.after_write(stamp_ns)
    }

    /// After each message: flush a chunk that went out, close one that is old enough, rotate a
    /// file that is full.
    fn after_write(&mut self, stamp_ns: u64) -> Result<(), RecordError> {
        let interval_ns = (self.config.flush_interval_s * 1e9) as u64;
        let sync = self.config.sync;
        let max = self.config.max_file_bytes;
        let file = self.file.as_mut().ok_or_else(|| closed(&self.files))?;
        let written = file.sink.lock().written;
        let since = *file.flushed_log_ns.get_or_insert(stamp_ns);
        if written != file.flushed_at {
            Self::flush_file(file, sync)?;
            file.flushed_log_ns = Some(stamp_ns);
        } else if stamp_ns.saturating_sub(since) >= interval_ns {
            Self::close_chunk(file, sync)?;
            file.flushed_log_ns = Some(stamp_ns);
        }
        if file.sink.lock().written >= max {
            self.rotate()?;
        }
        Ok(())
    }

    /// Hands the bytes written so far to the kernel (and the disk when `sync`).
    fn flush_file(file: &mut OpenFile, sync: bool) -> Result<(), RecordError> {
        let io_err = |path: &Path, action| {
            let path = path.to_path_buf();
            move |source| RecordError::Io {
                path,
                action,
                source,
            }
        };
        let mut s = file.sink.lock();
        s.file.flush().map_err(io_err(&file.path, "flushing"))?;
        if sync {
            s.file
                .get_ref()
                .sync_data()
                .map_err(io_err(&file.path, "syncing"))?;
        }
        file.flushed_at = s.written;
        Ok(())
    }

    /// Closes the open chunk and flushes it.
    fn close_chunk(file: &mut OpenFile, sync: bool) -> Result<(), RecordError> {
        file.writer.flush().map_err(|source| RecordError::Mcap {
            path: file.path.clone(),
            action: "closing a chunk",
            channel: "-",
            source,
        })?;
        Self::flush_file(file, sync)
    }

    /// Closes the open chunk and hands everything to the kernel now (before a risky operation,
    /// or on SIGTERM before [`Recorder::finish`]).
    pub fn flush(&mut self) -> Result<(), RecordError> {
        let sync = self.config.sync;
        let file = self.file.as_mut().ok_or_else(|| closed(&self.files))?;
        Self::close_chunk(file, sync)
    }

    /// Finishes the open file (summary, footer) and returns its size.
    fn finish_file(&mut self) -> Result<u64, RecordError> {
        let Some(mut file) = self.file.take() else {
            return Ok(0);
        };
        file.writer.finish().map_err(|source| RecordError::Mcap {
            path: file.path.clone(),
            action: "writing the summary",
            channel: "-",
            source,
        })?;
        // Always sync a finished file: rotation and shutdown are rare, and a finished file should
        // survive anything.
        Self::flush_file(&mut file, true)?;
        let bytes = file.sink.lock().written;
        self.finished_bytes += bytes;
        tracing::debug!(path = %file.path.display(), bytes, "finished log file");
        Ok(bytes)
    }

    fn rotate(&mut self) -> Result<(), RecordError> {
        self.finish_file()?;
        self.open_next()
    }

    /// Finishes the recording: the open file gets its summary and footer.
    pub fn finish(mut self) -> Result<RecordSummary, RecordError> {
        self.finish_file()?;
        Ok(RecordSummary {
            files: std::mem::take(&mut self.files),
            messages: self.messages,
            bytes: self.finished_bytes,
        })
    }
}

// The recorder runs on its own thread and replay may read on another: both must be `Send`.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Recorder>();
    assert_send::<LogReader>();
};

/// The error for a recorder whose file an earlier error closed.
fn closed(files: &[PathBuf]) -> RecordError {
    RecordError::Closed {
        path: files.last().cloned().unwrap_or_default(),
    }
}

/// Writes `data` on channel `id` of `file`, published at `stamp_ns` and logged then or at the
/// channel's latest log time, whichever is later (see the module documentation).
fn put(
    file: &mut OpenFile,
    id: u16,
    channel: &'static str,
    seq: u64,
    stamp_ns: u64,
    data: &[u8],
) -> Result<(), RecordError> {
    let log_ns = &mut file.channel_log_ns[usize::from(id)];
    *log_ns = (*log_ns).max(stamp_ns);
    let header = MessageHeader {
        channel_id: id,
        // mcap sequences are 32 bits; the full sequence is in the raw message.
        sequence: seq as u32,
        log_time: *log_ns,
        publish_time: stamp_ns,
    };
    file.writer
        .write_to_known_channel(&header, data)
        .map_err(|source| RecordError::Mcap {
            path: file.path.clone(),
            action: "writing a message",
            channel,
            source,
        })
}

impl Drop for Recorder {
    /// A recorder dropped without [`Recorder::finish`] (an error path) still finishes its file.
    fn drop(&mut self) {
        if self.file.is_some()
            && let Err(e) = self.finish_file()
        {
            tracing::error!(error = %e, "finishing the log on drop");
        }
    }
}
