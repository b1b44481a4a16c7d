//! The raw channels' encoding: every `sonic-ipc` message as packed little-endian fields.
//!
//! Why not the `repr(C)` bytes themselves: the structs have padding (a `Scan` ends in 4 bytes of
//! it), and reading padding is reading uninitialised memory. Why not JSON: `f32` through decimal
//! text round-trips only with care, and it is ten times larger. So each field is written in
//! declaration order, little-endian, with no padding; floats go through `to_bits`, so every value
//! (NaN payloads included) comes back bit-identical. Fixed-capacity arrays (`points`, `items`,
//! `stages`) carry only their `count` valid entries; entries past `count` come back as `Default`,
//! which no consumer reads (they all go through `count`).
//!
//! The schema of each raw channel is named after the message's iceoryx2 type name, which carries
//! [`LAYOUT_VERSION`] (`sonic::Scan::v1`); its data is the layout as text, written from the same
//! field lists as the codec (`packed!` below), so that a log explains itself. A reader built for
//! another layout refuses the channel instead of misreading it.

use std::fmt;
use std::sync::OnceLock;

use sonic_ipc::services;
use sonic_ipc::{
    Command, Decision, Detection, Detections, Header, Health, LAYOUT_VERSION, Odometry, Prediction,
    Predictions, Scan, ScanPoint, StageLatency, Track, Tracks, WheelCommand,
};

/// Message encoding of the raw channels; the number is [`LAYOUT_VERSION`].
pub const RAW_ENCODING: &str = "sonic-ipc/v1";
/// Schema encoding of the raw channels: a text description of the packed layout.
pub const RAW_SCHEMA_ENCODING: &str = "sonic-ipc-layout";

// The encoding string and every layout text below describe layout 1; a new layout must revisit
// them (and bump the type names in `ipc`).
const _: () = assert!(LAYOUT_VERSION == 1);

/// The field a decoding error is about: `count`, `header.seq`, `items.pos_m`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldName {
    /// The field it belongs to (`header`, `items`), if any.
    pub parent: Option<&'static str>,
    /// The field.
    pub field: &'static str,
}

impl FieldName {
    /// The name the fields of a message are under: `name` (empty for none).
    const fn root(name: &'static str) -> Self {
        Self {
            parent: None,
            field: name,
        }
    }

    /// Field `field` of this one. Only the innermost parent is kept: the messages nest one level
    /// deep (the header, the entries of an array).
    fn child(self, field: &'static str) -> Self {
        Self {
            parent: (!self.field.is_empty()).then_some(self.field),
            field,
        }
    }
}

impl fmt::Display for FieldName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(parent) = self.parent {
            write!(f, "{parent}.")?;
        }
        f.write_str(self.field)
    }
}

/// A raw message that does not decode.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The bytes end inside a field.
    #[error(
        "{type_name}: field `{field}` at byte {offset} needs {need} bytes, the message has {len}"
    )]
    Short {
        /// Schema name of the message.
        type_name: &'static str,
        /// The field being read.
        field: FieldName,
        /// Where it starts.
        offset: usize,
        /// Its size.
        need: usize,
        /// Message length.
        len: usize,
    },
    /// A count above the array's capacity.
    #[error("{type_name}: `{field}` = {value} exceeds the capacity {max}")]
    Count {
        /// Schema name of the message.
        type_name: &'static str,
        /// The count field.
        field: FieldName,
        /// Its value.
        value: u32,
        /// The capacity.
        max: usize,
    },
    /// Bytes left over after the last field.
    #[error("{type_name}: {extra} bytes after the last field (message of {len} bytes)")]
    Trailing {
        /// Schema name of the message.
        type_name: &'static str,
        /// Bytes left over.
        extra: usize,
        /// Message length.
        len: usize,
    },
}

/// Reads packed little-endian fields, naming the field that is short.
pub struct Dec<'a> {
    type_name: &'static str,
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Dec<'a> {
    fn new(type_name: &'static str, buf: &'a [u8]) -> Self {
        Self {
            type_name,
            buf,
            pos: 0,
        }
    }

    fn take<const N: usize>(&mut self, field: FieldName) -> Result<[u8; N], DecodeError> {
        let bytes = self
            .buf
            .get(self.pos..self.pos + N)
            .and_then(|s| <[u8; N]>::try_from(s).ok())
            .ok_or(DecodeError::Short {
                type_name: self.type_name,
                field,
                offset: self.pos,
                need: N,
                len: self.buf.len(),
            })?;
        self.pos += N;
        Ok(bytes)
    }

    fn finish(self) -> Result<(), DecodeError> {
        if self.pos != self.buf.len() {
            return Err(DecodeError::Trailing {
                type_name: self.type_name,
                extra: self.buf.len() - self.pos,
                len: self.buf.len(),
            });
        }
        Ok(())
    }
}

/// One line of a layout text: a field's name and its type (`pos_m`, `[f32; 2]`).
type Entry = (String, String);

/// A value with a packed encoding: the scalars little-endian, arrays entry by entry, structs
/// field by field in declaration order (through [`packed!`]), nothing between them.
pub trait Packed: Sized {
    /// Appends the encoding to `out`.
    fn put(&self, out: &mut Vec<u8>);
    /// Reads one value; `field` names it in the error when the bytes end inside it.
    fn get(d: &mut Dec<'_>, field: FieldName) -> Result<Self, DecodeError>;
    /// The type as the layout text writes it: `u32`, `[f32; 2]`, `{ id u64, pos_m [f32; 2] }`.
    fn type_text() -> String;
    /// Appends the layout entries of a field `name` of this type: the field itself; a struct
    /// gives each of its own fields instead, named `name.field` (`header.seq`).
    fn entries(name: &str, out: &mut Vec<Entry>) {
        out.push((name.to_owned(), Self::type_text()));
    }
}

/// Scalars are their little-endian bytes; `f32::to_le_bytes` is the IEEE-754 bits, so every
/// float (NaN payloads included) comes back bit-identical.
macro_rules! scalars {
    ($($t:ty),*) => {$(
        impl Packed for $t {
            fn put(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn get(d: &mut Dec<'_>, field: FieldName) -> Result<Self, DecodeError> {
                d.take(field).map(<$t>::from_le_bytes)
            }
            fn type_text() -> String {
                stringify!($t).to_owned()
            }
        }
    )*};
}

scalars!(u8, u32, u64, f32);

impl<T: Packed + Copy + Default, const N: usize> Packed for [T; N] {
    fn put(&self, out: &mut Vec<u8>) {
        for x in self {
            x.put(out);
        }
    }
    fn get(d: &mut Dec<'_>, field: FieldName) -> Result<Self, DecodeError> {
        let mut a = [T::default(); N];
        for x in &mut a {
            *x = T::get(d, field)?;
        }
        Ok(a)
    }
    fn type_text() -> String {
        format!("[{}; {N}]", T::type_text())
    }
}

/// Writes a count, clamped to the capacity, and that many entries, so that the entries written
/// always match the count written.
fn put_counted<T: Packed, const N: usize>(count: u32, items: &[T; N], out: &mut Vec<u8>) {
    let n = (count as usize).min(N);
    (n as u32).put(out);
    for x in &items[..n] {
        x.put(out);
    }
}

/// Reads a count and that many entries; the entries past it are `Default`.
fn get_counted<T: Packed + Copy + Default, const N: usize>(
    d: &mut Dec<'_>,
    count: FieldName,
    items: FieldName,
) -> Result<(u32, [T; N]), DecodeError> {
    let value = u32::get(d, count)?;
    if value as usize > N {
        return Err(DecodeError::Count {
            type_name: d.type_name,
            field: count,
            value,
            max: N,
        });
    }
    let mut a = [T::default(); N];
    for x in &mut a[..value as usize] {
        *x = T::get(d, items)?;
    }
    Ok((value, a))
}

/// The layout entries of the field that `_field` selects (it only names the field's type).
fn entries_of<S, T: Packed>(_field: fn(&S) -> &T, name: &str, out: &mut Vec<Entry>) {
    T::entries(name, out);
}

/// The layout entries of a counted array: `count u32`, then `items[count] { entry fields }`.
fn counted_entries<S, T: Packed, const N: usize>(
    _items: fn(&S) -> &[T; N],
    prefix: &str,
    [count, items]: [&str; 2],
    out: &mut Vec<Entry>,
) {
    out.push((format!("{prefix}{count}"), u32::type_text()));
    out.push((format!("{prefix}{items}[{count}]"), T::type_text()));
}

/// Implements [`Packed`] for the ipc structs from their field lists, in declaration order;
/// `count => items` is a count and the fixed-capacity array whose first `count` entries are
/// valid. The encoder destructures the struct and the decoder builds it with a full struct
/// literal, so that a field added in `ipc` fails to compile here instead of being dropped.
macro_rules! packed {
    ($($t:ident { $($f:ident $(=> $items:ident)?),* })*) => {$(
        impl Packed for $t {
            fn put(&self, out: &mut Vec<u8>) {
                let $t { $($f $(, $items)?),* } = self;
                $(packed!(@put out $f $($items)?);)*
            }
            fn get(d: &mut Dec<'_>, field: FieldName) -> Result<Self, DecodeError> {
                $(packed!(@get d field $f $($items)?);)*
                Ok($t { $($f $(, $items)?),* })
            }
            fn type_text() -> String {
                let mut entries = Vec::new();
                Self::entries("", &mut entries);
                let fields: Vec<_> = entries.iter().map(|(n, t)| format!("{n} {t}")).collect();
                format!("{{ {} }}", fields.join(", "))
            }
            fn entries(name: &str, out: &mut Vec<Entry>) {
                let prefix = if name.is_empty() { String::new() } else { format!("{name}.") };
                $(packed!(@entries out prefix $f $($items)?);)*
            }
        }
    )*};
    (@put $out:ident $f:ident) => {
        Packed::put($f, $out);
    };
    (@put $out:ident $count:ident $items:ident) => {
        put_counted(*$count, $items, $out);
    };
    (@get $d:ident $field:ident $f:ident) => {
        let $f = Packed::get($d, $field.child(stringify!($f)))?;
    };
    (@get $d:ident $field:ident $count:ident $items:ident) => {
        let ($count, $items) =
            get_counted($d, $field.child(stringify!($count)), $field.child(stringify!($items)))?;
    };
    (@entries $out:ident $prefix:ident $f:ident) => {
        entries_of(|m: &Self| &m.$f, &format!("{}{}", $prefix, stringify!($f)), $out);
    };
    (@entries $out:ident $prefix:ident $count:ident $items:ident) => {
        let names = [stringify!($count), stringify!($items)];
        counted_entries(|m: &Self| &m.$items, &$prefix, names, $out);
    };
}

packed! {
    Header { seq, stamp_ns, source_stamp_ns, epoch, reserved }
    ScanPoint { angle_rad, range_m, quality }
    Scan { header, count => points }
    Odometry { header, pos_m, yaw_rad, vel_mps, wheels_rad_s, battery_v }
    Detection { pos_m, confidence }
    Detections { header, count => items }
    Track { id, pos_m, vel_mps, radius_m, observed, reported, reserved }
    Tracks { header, count => items }
    Prediction { id, pos_m, radius_m, reported, future_m, uncertainty_m }
    Predictions { header, count => items }
    Decision { header, mode, vel_mps, goal_m, people, policy_ok }
    WheelCommand { header, wheels_rad_s, base_vel, stop_faults }
    Command { header, kind, xy }
    StageLatency { name, p50_us, p99_us, max_us, count, overruns }
    Health {
        header, node, mode, faults, people, scan_rate_hz, decision_rate_hz, stage_count => stages
    }
}

/// An ipc message the recorder can log on its raw channel and replay can decode.
pub trait Record: Packed + Copy + 'static {
    /// Which message this is.
    const KIND: Kind;
    /// The schema name: the iceoryx2 type name, which carries the layout version.
    const TYPE_NAME: &'static str;
    /// The name the message's fields are under: none, but for the clock, a bare [`Header`],
    /// whose fields are named as in every other message (`header.seq`).
    const ROOT: &'static str;

    /// The message's header; `stamp_ns` becomes the mcap log and publish time.
    fn header(&self) -> &Header;
    /// Wraps the message for the reader's stream.
    fn into_logged(self) -> LoggedMessage;

    /// Appends the packed encoding to `out`.
    fn encode(&self, out: &mut Vec<u8>) {
        self.put(out);
    }
    /// Decodes the packed encoding.
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let m = Self::get(&mut d, FieldName::root(Self::ROOT))?;
        d.finish()?;
        Ok(m)
    }
    /// The schema text: the packed layout, one field a line.
    fn layout() -> String {
        let mut entries = Vec::new();
        Self::entries(Self::ROOT, &mut entries);
        let mut text = format!(
            "{}: packed little-endian fields in this order, no padding; f32 as IEEE-754 bits; \
             arrays marked [count] hold only the valid entries\n",
            Self::TYPE_NAME
        );
        for (name, ty) in entries {
            text.push_str(&format!("{name} {ty}\n"));
        }
        text
    }
}

/// The raw channels, one row each: `Kind(payload in LoggedMessage): message = topic`; a row
/// ending in `as header` is a bare header. Generates [`Kind`], [`LoggedMessage`] and the
/// [`Record`] impls, so that a channel is added in one place.
macro_rules! channels {
    ($($(#[$doc:meta])* $k:ident($p:ty): $t:ident = $topic:ident $(as $root:ident)?,)*) => {
        /// Which ipc message a value is; indexes the recorder's raw channel table.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Kind {
            $($(#[$doc])* $k,)*
        }

        impl Kind {
            /// Every kind, in channel order.
            pub const ALL: [Kind; [$(Kind::$k),*].len()] = [$(Kind::$k),*];

            /// The raw channel's topic: the iceoryx2 service name.
            pub fn topic(self) -> &'static str {
                match self {
                    $(Kind::$k => services::$topic.name,)*
                }
            }

            /// The raw channel's schema name: the iceoryx2 type name with the layout version.
            pub fn type_name(self) -> &'static str {
                match self {
                    $(Kind::$k => $t::TYPE_NAME,)*
                }
            }

            /// The raw channel's schema text (written once, on the first call).
            pub fn layout(self) -> &'static str {
                static TEXT: OnceLock<[String; Kind::ALL.len()]> = OnceLock::new();
                let text = TEXT.get_or_init(|| {
                    Kind::ALL.map(|k| match k {
                        $(Kind::$k => $t::layout(),)*
                    })
                });
                &text[self as usize]
            }
        }

        /// One raw message read back from a log, in log order.
        ///
        /// The large messages are boxed so that the enum stays small when it is moved through
        /// iterators.
        #[derive(Debug, Clone)]
        pub enum LoggedMessage {
            $($(#[$doc])* $k($p),)*
        }

        impl LoggedMessage {
            /// Which message this is.
            pub fn kind(&self) -> Kind {
                match self {
                    $(LoggedMessage::$k(_) => Kind::$k,)*
                }
            }

            /// The message's header.
            pub fn header(&self) -> &Header {
                match self {
                    $(LoggedMessage::$k(m) => m.header(),)*
                }
            }

            /// Appends the packed encoding (the raw channel's bytes) to `out`.
            pub fn encode(&self, out: &mut Vec<u8>) {
                match self {
                    $(LoggedMessage::$k(m) => m.encode(out),)*
                }
            }

            /// Decodes a raw message of `kind`.
            pub fn decode(kind: Kind, bytes: &[u8]) -> Result<Self, DecodeError> {
                Ok(match kind {
                    $(Kind::$k => $t::decode(bytes)?.into_logged(),)*
                })
            }
        }

        $(
            impl Record for $t {
                const KIND: Kind = Kind::$k;
                const TYPE_NAME: &'static str = concat!("sonic::", stringify!($t), "::v1");
                const ROOT: &'static str = channels!(@root $($root)?);

                fn header(&self) -> &Header {
                    channels!(@header self $($root)?)
                }
                fn into_logged(self) -> LoggedMessage {
                    LoggedMessage::$k(self.into())
                }
            }
        )*
    };
    (@root) => { "" };
    (@root $root:ident) => { stringify!($root) };
    (@header $m:ident) => { &$m.header };
    (@header $m:ident $root:ident) => { $m };
}

channels! {
    /// `sonic/scan`: [`Scan`].
    Scan(Box<Scan>): Scan = SCAN,
    /// `sonic/odom`: [`Odometry`].
    Odometry(Odometry): Odometry = ODOM,
    /// `sonic/detections`: [`Detections`].
    Detections(Box<Detections>): Detections = DETECTIONS,
    /// `sonic/tracks`: [`Tracks`].
    Tracks(Box<Tracks>): Tracks = TRACKS,
    /// `sonic/predictions`: [`Predictions`].
    Predictions(Box<Predictions>): Predictions = PREDICTIONS,
    /// `sonic/decision`: [`Decision`].
    Decision(Decision): Decision = DECISION,
    /// `sonic/wheels`: [`WheelCommand`].
    Wheels(WheelCommand): WheelCommand = WHEELS,
    /// `sonic/command`: [`Command`].
    Command(Command): Command = COMMAND,
    /// `sonic/health`: [`Health`].
    Health(Box<Health>): Health = HEALTH,
    /// `sonic/clock`: the simulated clock, a bare [`Header`].
    Clock(Header): Header = CLOCK as header,
}

impl Kind {
    /// The kind whose raw channel is `topic`.
    pub fn from_topic(topic: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.topic() == topic)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;
    use sonic_ipc::MAX_PEOPLE;

    /// The schema names must be the iceoryx2 type names, so that both change together.
    #[test]
    fn type_names_match_ipc() {
        // SAFETY: `type_name` only returns the `#[type_name]` string; nothing is shared.
        let ipc = unsafe {
            [
                <Scan as ZeroCopySend>::type_name(),
                <Odometry as ZeroCopySend>::type_name(),
                <Detections as ZeroCopySend>::type_name(),
                <Tracks as ZeroCopySend>::type_name(),
                <Predictions as ZeroCopySend>::type_name(),
                <Decision as ZeroCopySend>::type_name(),
                <WheelCommand as ZeroCopySend>::type_name(),
                <sonic_ipc::Command as ZeroCopySend>::type_name(),
                <Health as ZeroCopySend>::type_name(),
                <Header as ZeroCopySend>::type_name(),
            ]
        };
        let ours: Vec<_> = Kind::ALL.iter().map(|k| k.type_name()).collect();
        assert_eq!(ours, ipc);
        for k in Kind::ALL {
            assert!(k.layout().starts_with(k.type_name()), "{k:?}");
            assert_eq!(Kind::from_topic(k.topic()), Some(k));
        }
    }

    #[test]
    fn short_and_trailing_bytes_name_the_field() {
        let mut buf = Vec::new();
        let c = Command {
            kind: 4,
            xy: [1.5, f32::from_bits(0x7fc0_0001)],
            ..Command::default()
        };
        c.encode(&mut buf);
        assert_eq!(buf.len(), 32 + 4 + 8);
        let back = Command::decode(&buf).unwrap();
        assert_eq!(back.xy[1].to_bits(), 0x7fc0_0001);
        let err = Command::decode(&buf[..38]).unwrap_err();
        assert!(err.to_string().contains("`xy`"), "{err}");
        buf.push(0);
        let err = Command::decode(&buf).unwrap_err();
        assert!(
            matches!(err, DecodeError::Trailing { extra: 1, .. }),
            "{err}"
        );
    }

    #[test]
    fn count_above_capacity_is_refused() {
        let mut buf = Vec::new();
        Header::default().put(&mut buf);
        (MAX_PEOPLE as u32 + 1).put(&mut buf);
        let err = Tracks::decode(&buf).unwrap_err();
        assert!(
            matches!(err, DecodeError::Count { field, .. } if field.to_string() == "count"),
            "{err}"
        );
    }

    /// Errors name nested fields as the layout does: `header.seq` (in the clock's bare header
    /// too), `stages.name`.
    #[test]
    fn nested_fields_are_named_as_in_the_layout() {
        let err = Header::decode(&[0; 7]).unwrap_err();
        assert!(err.to_string().contains("`header.seq` at byte 0"), "{err}");
        let mut buf = Vec::new();
        let mut health = Health {
            stage_count: 1,
            ..Health::default()
        };
        health.stages[0].name[0] = b'x';
        health.encode(&mut buf);
        let err = Health::decode(&buf[..buf.len() - 30]).unwrap_err();
        assert!(err.to_string().contains("`stages.name`"), "{err}");
        assert_eq!(Health::decode(&buf).unwrap().stages[0], health.stages[0]);
        assert!(Kind::Health.layout().contains(
            "\nstage_count u32\nstages[stage_count] { name [u8; 16], p50_us f32, p99_us f32, \
             max_us f32, count u32, overruns u32 }\n"
        ));
    }
}
