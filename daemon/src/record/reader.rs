//! Reading the raw ipc messages back, for replay and post-mortems.

// A read error carries the file, the channel and the mcap or decode cause (about 140 bytes); it
// ends a read, so its size costs nothing on the path of the messages.
#![allow(clippy::result_large_err)]

use std::cell::Cell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::panic::{self, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Once;

use mcap::sans_io::{
    LinearReadEvent, LinearReader, LinearReaderOptions, MessageReadEvent, MessageReader,
};
use mcap::{McapError, Message};

use super::codec::{DecodeError, Kind, LoggedMessage, RAW_ENCODING};
use super::{RecordError, Recorder};

/// A failure reading a log, naming the file and, where there is one, the channel.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file cannot be opened or read.
    #[error("{}: {action}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The cause.
        source: io::Error,
    },
    /// The file is not a readable mcap (a chunk whose CRC does not match, ...).
    #[error("{}: {}", path.display(), one_line(source))]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: McapError,
    },
    /// A record the mcap crate panicked on (its 0.26 readers index out of bounds on some damaged
    /// records, such as an attachment shorter than its header).
    #[error("{}: damaged record, the mcap reader gave up: {detail}", path.display())]
    Damaged {
        /// The file.
        path: PathBuf,
        /// The reader's panic message.
        detail: String,
    },

    /// A raw channel whose schema is another layout than this build's.
    #[error(
        "{}: channel `{topic}` has schema `{found}`, this build reads `{expected}` \
         (recorded by another ipc layout version)",
        path.display()
    )]
    Layout {
        /// The file.
        path: PathBuf,
        /// The channel.
        topic: String,
        /// Its schema name.
        found: String,
        /// The schema name this build expects.
        expected: &'static str,
    },
    /// A raw message that does not decode.
    #[error("{}: channel `{topic}`, message {sequence} at log time {log_time_ns} ns: {source}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// The channel.
        topic: &'static str,
        /// The mcap sequence number.
        sequence: u32,
        /// The mcap log time.
        log_time_ns: u64,
        /// The cause.
        source: DecodeError,
    },
}

/// The mcap crate's message on one line: its parse errors draw a backtrace box over several.
fn one_line(e: &McapError) -> String {
    let text = e.to_string();
    let words: Vec<&str> = text
        .lines()
        .map(|l| l.trim_matches(|c: char| !c.is_alphanumeric() && c != '`' && c != '(' && c != ')'))
        .filter(|l| !l.is_empty() && !l.contains("Backtrace"))
        .collect();
    words.join("; ")
}

thread_local! {
    /// Whether this thread is inside [`guarded`], whose panics are errors, not crashes.
    static GUARDED: Cell<bool> = const { Cell::new(false) };
}

/// Runs one call into the mcap crate on the file `path`, a panic of the crate becoming
/// [`ReadError::Damaged`]: `sonicd replay` of a damaged log then refuses in one line instead of
/// aborting with a backtrace (the fuzzer's reproducers are in `daemon/fuzz/regressions`). The
/// panic hook stays silent for these panics only.
fn guarded<T>(path: &Path, call: impl FnOnce() -> T) -> Result<T, ReadError> {
    static QUIET_HOOK: Once = Once::new();
    QUIET_HOOK.call_once(|| {
        let previous = panic::take_hook();
        panic::set_hook(Box::new(move |info| {
            if !GUARDED.get() {
                previous(info);
            }
        }));
    });
    GUARDED.set(true);
    let result = panic::catch_unwind(AssertUnwindSafe(call));
    GUARDED.set(false);
    result.map_err(|payload| ReadError::Damaged {
        path: path.to_path_buf(),
        detail: payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("panic")
            .to_owned(),
    })
}

/// Longest record, and largest decompressed chunk, accepted: the mcap crate allocates what a
/// record's length says, so an unchecked length of a damaged file could ask for exabytes. The
/// recorder's chunks are about `chunk_bytes` (1 MiB).
const MAX_RECORD_BYTES: usize = 256 << 20;

/// What reading checks: each chunk's CRC before any of its messages is yielded (a torn chunk
/// yields nothing rather than a few messages and then an error), every record's length, the CRC
/// of the data section (damage outside the chunks) and of the summary.
fn checked() -> LinearReaderOptions {
    LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_record_length_limit(MAX_RECORD_BYTES)
}

/// The raw ipc messages of one log file, in log order (the order they were recorded in).
///
/// A file cut off by SIGKILL (no footer, the last chunk incomplete) yields every message of its
/// complete chunks and then ends; [`LogReader::truncated`] then says so. Damage other than a
/// missing tail (a chunk whose CRC does not match, garbage, a message that does not decode) is an
/// error, and the last item. The `foxglove/*` channels are skipped.
pub struct LogReader {
    path: PathBuf,
    inner: Messages,
    truncated: bool,
    done: bool,
    skipped: u64,
}

/// A log file as the mcap crate's sans-io readers take it in. Each read is capped at the bytes the
/// file still has: the readers size (and zero) their buffer to what they ask for, and a damaged
/// length asks for up to [`MAX_RECORD_BYTES`], so an uncapped 100-byte file could cost a 256 MiB
/// allocation on its way to its end. The length is measured again when the count runs out, so a
/// file still being written is read as far as it has got.
struct Source {
    file: BufReader<File>,
    pos: u64,
    len: u64,
}

impl Source {
    fn open(path: &Path) -> Result<Self, ReadError> {
        let file = File::open(path).map_err(|source| ReadError::Io {
            path: path.to_path_buf(),
            action: "opening",
            source,
        })?;
        Ok(Self {
            file: BufReader::with_capacity(256 * 1024, file),
            pos: 0,
            len: 0,
        })
    }

    /// Answers a reader's request for `need` bytes: at most what the file has left, into the
    /// buffer `insert` gives for that many. Returns the bytes read, 0 at the end of the file.
    fn feed<'b>(
        &mut self,
        need: usize,
        insert: impl FnOnce(usize) -> &'b mut [u8],
    ) -> io::Result<usize> {
        if self.pos >= self.len {
            self.len = self.file.get_ref().metadata()?.len();
        }
        let left = usize::try_from(self.len.saturating_sub(self.pos)).unwrap_or(usize::MAX);
        let buf = insert(need.min(left));
        let read = loop {
            match self.file.read(buf) {
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                r => break r?,
            }
        };
        self.pos += read as u64;
        Ok(read)
    }
}

/// Every mcap message of a log file in file order, checked as [`checked`] says.
struct Messages {
    source: Source,
    reader: MessageReader,
}

fn messages(path: &Path) -> Result<Messages, ReadError> {
    Ok(Messages {
        source: Source::open(path)?,
        reader: MessageReader::new_with_options(checked()),
    })
}

impl Iterator for Messages {
    type Item = Result<Message<'static>, McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.reader.next_event()? {
                Ok(MessageReadEvent::ReadRequest(need)) => {
                    match self.source.feed(need, |n| self.reader.insert(n)) {
                        Ok(read) => self.reader.notify_read(read),
                        Err(e) => return Some(Err(e.into())),
                    }
                }
                Ok(MessageReadEvent::Message(msg)) => return Some(Ok(msg)),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Opens a log file for reading; see [`LogReader`].
pub fn read_log(path: impl AsRef<Path>) -> Result<LogReader, ReadError> {
    let path = path.as_ref().to_path_buf();
    Ok(LogReader {
        inner: messages(&path)?,
        path,
        truncated: false,
        done: false,
        skipped: 0,
    })
}

impl LogReader {
    /// The file being read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the file ended before its footer (a recorder that was killed, or a file still
    /// being written). Meaningful once the iterator has ended.
    pub fn truncated(&self) -> bool {
        self.truncated
    }

    /// Messages on raw channels of ipc types this build does not know, skipped.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }
}

impl Iterator for LogReader {
    type Item = Result<LoggedMessage, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            let next = match guarded(&self.path, || self.inner.next()) {
                Ok(next) => next?,
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            let msg = match next {
                Ok(msg) => msg,
                Err(McapError::UnexpectedEof) => {
                    self.done = true;
                    self.truncated = true;
                    tracing::warn!(path = %self.path.display(), "log ends without its footer (recorder killed?)");
                    return None;
                }
                Err(source) => {
                    self.done = true;
                    return Some(Err(ReadError::Mcap {
                        path: self.path.clone(),
                        source,
                    }));
                }
            };
            if msg.channel.message_encoding != RAW_ENCODING {
                continue;
            }
            let Some(kind) = Kind::from_topic(&msg.channel.topic) else {
                self.skipped += 1;
                continue;
            };
            let schema = msg.channel.schema.as_ref().map(|s| s.name.as_str());
            if schema != Some(kind.type_name()) {
                self.done = true;
                return Some(Err(ReadError::Layout {
                    path: self.path.clone(),
                    topic: msg.channel.topic.clone(),
                    // The name is the file's: escaped, so that the error stays one line.
                    found: schema.unwrap_or("").escape_debug().to_string(),
                    expected: kind.type_name(),
                }));
            }
            let decoded = LoggedMessage::decode(kind, &msg.data);
            self.done = decoded.is_err();
            return Some(decoded.map_err(|source| ReadError::Decode {
                path: self.path.clone(),
                topic: kind.topic(),
                sequence: msg.sequence,
                log_time_ns: msg.log_time,
                source,
            }));
        }
        None
    }
}

/// The entries of the first metadata record named `name` in `path`, if it has one (the recorder
/// writes its records at the start of every file). Chunks are skipped, not decompressed, so even
/// a long file costs only its reading; a file cut off by SIGKILL is read up to the cut.
pub fn read_metadata(
    path: impl AsRef<Path>,
    name: &str,
) -> Result<Option<BTreeMap<String, String>>, ReadError> {
    let path = path.as_ref();
    let mcap_err = |source| ReadError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    let mut source = Source::open(path)?;
    let mut reader = LinearReader::new_with_options(checked().with_emit_chunks(true));
    while let Some(event) = guarded(path, || reader.next_event())? {
        match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let read =
                    source
                        .feed(need, |n| reader.insert(n))
                        .map_err(|source| ReadError::Io {
                            path: path.to_path_buf(),
                            action: "reading",
                            source,
                        })?;
                reader.notify_read(read);
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                match guarded(path, || mcap::parse_record(opcode, data))?.map_err(mcap_err)? {
                    mcap::records::Record::Metadata(m) if m.name == name => {
                        return Ok(Some(m.metadata));
                    }
                    // The summary repeats no metadata: nothing more to find after the data.
                    mcap::records::Record::DataEnd(_) => break,
                    _ => {}
                }
            }
            Err(McapError::UnexpectedEof) => break,
            Err(source) => return Err(mcap_err(source)),
        }
    }
    Ok(None)
}

/// The files of a recording in `dir` named `base_name`, in recording order (`base_name.mcap`,
/// then `base_name-0001.mcap`, ...), stopping at the first number missing.
pub fn log_files(dir: impl AsRef<Path>, base_name: &str) -> Vec<PathBuf> {
    let dir = dir.as_ref();
    (0..)
        .map(|i| Recorder::file_path(dir, base_name, i))
        .take_while(|p| p.is_file())
        .collect()
}

/// What [`recover`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Recovered {
    /// mcap messages copied, all channels.
    pub messages: u64,
    /// Whether the source lacked its footer.
    pub truncated: bool,
}

/// A failure of [`recover`]: reading the source or writing the copy.
#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    /// Reading the source.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// Writing the copy.
    #[error(transparent)]
    Write(#[from] RecordError),
}

/// Copies every message of `src` that survives (all of them, or those of the complete chunks of a
/// file cut off by SIGKILL) into a complete, indexed mcap at `dst`, with the schemas and channels
/// those messages use and the run's metadata record (so that the copy replays).
///
/// Foxglove and the mcap readers open an unfinished file too, but only by scanning all of it; the
/// copy has its summary, so it opens at once and seeks.
pub fn recover(src: impl AsRef<Path>, dst: impl AsRef<Path>) -> Result<Recovered, RecoverError> {
    let (src, dst) = (src.as_ref(), dst.as_ref());
    let write_err = |action: &'static str| {
        move |source| RecordError::Mcap {
            path: dst.to_path_buf(),
            action,
            channel: "-",
            source,
        }
    };
    let file = File::create(dst).map_err(|source| RecordError::Io {
        path: dst.to_path_buf(),
        action: "creating",
        source,
    })?;
    let mut writer = mcap::WriteOptions::new()
        .library(concat!(
            "sonicd ",
            env!("CARGO_PKG_VERSION"),
            " (recovered)"
        ))
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .create(std::io::BufWriter::new(file))
        .map_err(write_err("starting the file"))?;
    // The run description goes with the messages, so that the copy replays.
    if let Some(metadata) = read_metadata(src, super::node::RUN_METADATA)? {
        writer
            .write_metadata(&mcap::records::Metadata {
                name: super::node::RUN_METADATA.to_owned(),
                metadata,
            })
            .map_err(write_err("writing the metadata"))?;
    }
    let mut done = Recovered {
        messages: 0,
        truncated: false,
    };
    let mut messages = messages(src)?;
    while let Some(msg) = guarded(src, || messages.next())? {
        match msg {
            Ok(msg) => {
                writer.write(&msg).map_err(write_err("writing a message"))?;
                done.messages += 1;
            }
            Err(McapError::UnexpectedEof) => {
                done.truncated = true;
                break;
            }
            Err(source) => {
                return Err(ReadError::Mcap {
                    path: src.to_path_buf(),
                    source,
                }
                .into());
            }
        }
    }
    writer.finish().map_err(write_err("writing the summary"))?;
    let mut inner = writer.into_inner();
    std::io::Write::flush(&mut inner).map_err(|source| RecordError::Io {
        path: dst.to_path_buf(),
        action: "flushing",
        source,
    })?;
    Ok(done)
}
