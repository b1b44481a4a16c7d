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
//! [`LAYOUT_VERSION`] (`sonic::Scan::v1`); its data is the field list below as text, so that a log
//! explains itself. A reader built for another layout refuses the channel instead of misreading it.

use sonic_ipc::services;
use sonic_ipc::{
    Command, Decision, Detection, Detections, Header, Health, LAYOUT_VERSION, MAX_PEOPLE,
    MAX_SCAN_POINTS, MAX_STAGES, Odometry, PRED_STEPS, Prediction, Predictions, Scan, ScanPoint,
    StageLatency, Track, Tracks, WheelCommand,
};

/// Message encoding of the raw channels; the number is [`LAYOUT_VERSION`].
pub const RAW_ENCODING: &str = "sonic-ipc/v1";
/// Schema encoding of the raw channels: a text description of the packed layout.
pub const RAW_SCHEMA_ENCODING: &str = "sonic-ipc-layout";

// The encoding string and every layout text below describe layout 1; a new layout must revisit
// them (and bump the type names in `ipc`).
const _: () = assert!(LAYOUT_VERSION == 1);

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
        field: &'static str,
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
        field: &'static str,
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

/// Appends packed little-endian fields.
struct Enc<'a>(&'a mut Vec<u8>);

impl Enc<'_> {
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.u32(v.to_bits());
    }
    fn f32s(&mut self, v: &[f32]) {
        for x in v {
            self.f32(*x);
        }
    }
    fn header(&mut self, h: &Header) {
        let Header {
            seq,
            stamp_ns,
            source_stamp_ns,
            epoch,
            reserved,
        } = h;
        self.u64(*seq);
        self.u64(*stamp_ns);
        self.u64(*source_stamp_ns);
        self.u32(*epoch);
        self.u32(*reserved);
    }
    /// Writes `count` clamped to the capacity and returns it, so that the entries written always
    /// match the count written.
    fn count(&mut self, count: u32, max: usize) -> usize {
        let n = (count as usize).min(max);
        self.u32(n as u32);
        n
    }
}

/// Reads packed little-endian fields, naming the field that is short.
struct Dec<'a> {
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
    fn take<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], DecodeError> {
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
    fn u64(&mut self, field: &'static str) -> Result<u64, DecodeError> {
        self.take::<8>(field).map(u64::from_le_bytes)
    }
    fn u32(&mut self, field: &'static str) -> Result<u32, DecodeError> {
        self.take::<4>(field).map(u32::from_le_bytes)
    }
    fn f32(&mut self, field: &'static str) -> Result<f32, DecodeError> {
        self.u32(field).map(f32::from_bits)
    }
    fn f32s<const N: usize>(&mut self, field: &'static str) -> Result<[f32; N], DecodeError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f32(field)?;
        }
        Ok(out)
    }
    fn header(&mut self) -> Result<Header, DecodeError> {
        Ok(Header {
            seq: self.u64("header.seq")?,
            stamp_ns: self.u64("header.stamp_ns")?,
            source_stamp_ns: self.u64("header.source_stamp_ns")?,
            epoch: self.u32("header.epoch")?,
            reserved: self.u32("header.reserved")?,
        })
    }
    fn count(&mut self, field: &'static str, max: usize) -> Result<u32, DecodeError> {
        let value = self.u32(field)?;
        if value as usize > max {
            return Err(DecodeError::Count {
                type_name: self.type_name,
                field,
                value,
                max,
            });
        }
        Ok(value)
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

/// Which ipc message a value is; indexes the recorder's raw channel table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kind {
    /// [`Scan`].
    Scan = 0,
    /// [`Odometry`].
    Odometry,
    /// [`Detections`].
    Detections,
    /// [`Tracks`].
    Tracks,
    /// [`Predictions`].
    Predictions,
    /// [`Decision`].
    Decision,
    /// [`WheelCommand`].
    Wheels,
    /// [`Command`].
    Command,
    /// [`Health`].
    Health,
    /// The simulated clock ([`Header`] on `sonic/clock`).
    Clock,
}

impl Kind {
    /// Every kind, in channel order.
    pub const ALL: [Kind; 10] = [
        Kind::Scan,
        Kind::Odometry,
        Kind::Detections,
        Kind::Tracks,
        Kind::Predictions,
        Kind::Decision,
        Kind::Wheels,
        Kind::Command,
        Kind::Health,
        Kind::Clock,
    ];

    /// The raw channel's topic: the iceoryx2 service name.
    pub fn topic(self) -> &'static str {
        match self {
            Kind::Scan => Scan::TOPIC,
            Kind::Odometry => Odometry::TOPIC,
            Kind::Detections => Detections::TOPIC,
            Kind::Tracks => Tracks::TOPIC,
            Kind::Predictions => Predictions::TOPIC,
            Kind::Decision => Decision::TOPIC,
            Kind::Wheels => WheelCommand::TOPIC,
            Kind::Command => Command::TOPIC,
            Kind::Health => Health::TOPIC,
            Kind::Clock => Header::TOPIC,
        }
    }

    /// The raw channel's schema name: the iceoryx2 type name with the layout version.
    pub fn type_name(self) -> &'static str {
        match self {
            Kind::Scan => Scan::TYPE_NAME,
            Kind::Odometry => Odometry::TYPE_NAME,
            Kind::Detections => Detections::TYPE_NAME,
            Kind::Tracks => Tracks::TYPE_NAME,
            Kind::Predictions => Predictions::TYPE_NAME,
            Kind::Decision => Decision::TYPE_NAME,
            Kind::Wheels => WheelCommand::TYPE_NAME,
            Kind::Command => Command::TYPE_NAME,
            Kind::Health => Health::TYPE_NAME,
            Kind::Clock => Header::TYPE_NAME,
        }
    }

    /// The raw channel's schema text.
    pub fn layout(self) -> &'static str {
        match self {
            Kind::Scan => Scan::LAYOUT,
            Kind::Odometry => Odometry::LAYOUT,
            Kind::Detections => Detections::LAYOUT,
            Kind::Tracks => Tracks::LAYOUT,
            Kind::Predictions => Predictions::LAYOUT,
            Kind::Decision => Decision::LAYOUT,
            Kind::Wheels => WheelCommand::LAYOUT,
            Kind::Command => Command::LAYOUT,
            Kind::Health => Health::LAYOUT,
            Kind::Clock => Header::LAYOUT,
        }
    }

    /// The kind whose raw channel is `topic`.
    pub fn from_topic(topic: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.topic() == topic)
    }
}

/// An ipc message the recorder can log on its raw channel and replay can decode.
pub trait Record: Copy + 'static {
    /// Which message this is.
    const KIND: Kind;
    /// The raw channel's topic: the iceoryx2 service name (`sonic/scan`).
    const TOPIC: &'static str;
    /// The schema name: the iceoryx2 type name, which carries the layout version.
    const TYPE_NAME: &'static str;
    /// The schema text: the packed layout.
    const LAYOUT: &'static str;

    /// The message's header; `stamp_ns` becomes the mcap log and publish time.
    fn header(&self) -> &Header;
    /// Appends the packed encoding to `out`.
    fn encode(&self, out: &mut Vec<u8>);
    /// Decodes the packed encoding.
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError>;
    /// Wraps the message for the reader's stream.
    fn into_logged(self) -> LoggedMessage;
}

/// One raw message read back from a log, in log order.
///
/// The large messages are boxed so that the enum stays small when it is moved through iterators.
#[derive(Debug, Clone)]
pub enum LoggedMessage {
    /// `sonic/scan`.
    Scan(Box<Scan>),
    /// `sonic/odom`.
    Odometry(Odometry),
    /// `sonic/detections`.
    Detections(Box<Detections>),
    /// `sonic/tracks`.
    Tracks(Box<Tracks>),
    /// `sonic/predictions`.
    Predictions(Box<Predictions>),
    /// `sonic/decision`.
    Decision(Decision),
    /// `sonic/wheels`.
    Wheels(WheelCommand),
    /// `sonic/command`.
    Command(Command),
    /// `sonic/health`.
    Health(Box<Health>),
    /// `sonic/clock`.
    Clock(Header),
}

impl LoggedMessage {
    /// Which message this is.
    pub fn kind(&self) -> Kind {
        match self {
            LoggedMessage::Scan(_) => Kind::Scan,
            LoggedMessage::Odometry(_) => Kind::Odometry,
            LoggedMessage::Detections(_) => Kind::Detections,
            LoggedMessage::Tracks(_) => Kind::Tracks,
            LoggedMessage::Predictions(_) => Kind::Predictions,
            LoggedMessage::Decision(_) => Kind::Decision,
            LoggedMessage::Wheels(_) => Kind::Wheels,
            LoggedMessage::Command(_) => Kind::Command,
            LoggedMessage::Health(_) => Kind::Health,
            LoggedMessage::Clock(_) => Kind::Clock,
        }
    }

    /// The message's header.
    pub fn header(&self) -> &Header {
        match self {
            LoggedMessage::Scan(m) => &m.header,
            LoggedMessage::Odometry(m) => &m.header,
            LoggedMessage::Detections(m) => &m.header,
            LoggedMessage::Tracks(m) => &m.header,
            LoggedMessage::Predictions(m) => &m.header,
            LoggedMessage::Decision(m) => &m.header,
            LoggedMessage::Wheels(m) => &m.header,
            LoggedMessage::Command(m) => &m.header,
            LoggedMessage::Health(m) => &m.header,
            LoggedMessage::Clock(m) => m,
        }
    }

    /// Appends the packed encoding (the raw channel's bytes) to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        match self {
            LoggedMessage::Scan(m) => m.encode(out),
            LoggedMessage::Odometry(m) => m.encode(out),
            LoggedMessage::Detections(m) => m.encode(out),
            LoggedMessage::Tracks(m) => m.encode(out),
            LoggedMessage::Predictions(m) => m.encode(out),
            LoggedMessage::Decision(m) => m.encode(out),
            LoggedMessage::Wheels(m) => m.encode(out),
            LoggedMessage::Command(m) => m.encode(out),
            LoggedMessage::Health(m) => m.encode(out),
            LoggedMessage::Clock(m) => m.encode(out),
        }
    }

    /// Decodes a raw message of `kind`.
    pub fn decode(kind: Kind, bytes: &[u8]) -> Result<Self, DecodeError> {
        Ok(match kind {
            Kind::Scan => Scan::decode(bytes)?.into_logged(),
            Kind::Odometry => Odometry::decode(bytes)?.into_logged(),
            Kind::Detections => Detections::decode(bytes)?.into_logged(),
            Kind::Tracks => Tracks::decode(bytes)?.into_logged(),
            Kind::Predictions => Predictions::decode(bytes)?.into_logged(),
            Kind::Decision => Decision::decode(bytes)?.into_logged(),
            Kind::Wheels => WheelCommand::decode(bytes)?.into_logged(),
            Kind::Command => Command::decode(bytes)?.into_logged(),
            Kind::Health => Health::decode(bytes)?.into_logged(),
            Kind::Clock => Header::decode(bytes)?.into_logged(),
        })
    }
}

/// The header fields, first in every layout.
macro_rules! header_layout {
    () => {
        "header.seq u64\nheader.stamp_ns u64\nheader.source_stamp_ns u64\nheader.epoch u32\n\
         header.reserved u32\n"
    };
}

/// The layout preamble naming the type.
macro_rules! layout {
    ($name:literal, $fields:expr) => {
        concat!(
            $name,
            ": packed little-endian fields in this order, no padding; f32 as IEEE-754 bits; ",
            "arrays marked [count] hold only the valid entries\n",
            header_layout!(),
            $fields
        )
    };
}

// Every encoder destructures its message exhaustively and every decoder builds it with a full
// struct literal, so that a field added in `ipc` fails to compile here instead of being dropped.

impl Record for Header {
    const KIND: Kind = Kind::Clock;
    const TOPIC: &'static str = services::CLOCK.name;
    const TYPE_NAME: &'static str = "sonic::Header::v1";
    const LAYOUT: &'static str = layout!("sonic::Header::v1", "");

    fn header(&self) -> &Header {
        self
    }
    fn encode(&self, out: &mut Vec<u8>) {
        Enc(out).header(self);
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let m = d.header()?;
        d.finish()?;
        Ok(m)
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Clock(self)
    }
}

impl Record for Scan {
    const KIND: Kind = Kind::Scan;
    const TOPIC: &'static str = services::SCAN.name;
    const TYPE_NAME: &'static str = "sonic::Scan::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Scan::v1",
        "count u32\npoints[count] { angle_rad f32, range_m f32, quality u32 }\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Scan {
            header,
            count,
            points,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        let n = e.count(*count, MAX_SCAN_POINTS);
        for ScanPoint {
            angle_rad,
            range_m,
            quality,
        } in &points[..n]
        {
            e.f32(*angle_rad);
            e.f32(*range_m);
            e.u32(*quality);
        }
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let header = d.header()?;
        let count = d.count("count", MAX_SCAN_POINTS)?;
        let mut points = [ScanPoint::default(); MAX_SCAN_POINTS];
        for p in &mut points[..count as usize] {
            *p = ScanPoint {
                angle_rad: d.f32("points.angle_rad")?,
                range_m: d.f32("points.range_m")?,
                quality: d.u32("points.quality")?,
            };
        }
        d.finish()?;
        Ok(Scan {
            header,
            count,
            points,
        })
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Scan(Box::new(self))
    }
}

impl Record for Odometry {
    const KIND: Kind = Kind::Odometry;
    const TOPIC: &'static str = services::ODOM.name;
    const TYPE_NAME: &'static str = "sonic::Odometry::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Odometry::v1",
        "pos_m [f32; 2]\nyaw_rad f32\nvel_mps [f32; 2]\nwheels_rad_s [f32; 4]\nbattery_v f32\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Odometry {
            header,
            pos_m,
            yaw_rad,
            vel_mps,
            wheels_rad_s,
            battery_v,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        e.f32s(pos_m);
        e.f32(*yaw_rad);
        e.f32s(vel_mps);
        e.f32s(wheels_rad_s);
        e.f32(*battery_v);
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let m = Odometry {
            header: d.header()?,
            pos_m: d.f32s("pos_m")?,
            yaw_rad: d.f32("yaw_rad")?,
            vel_mps: d.f32s("vel_mps")?,
            wheels_rad_s: d.f32s("wheels_rad_s")?,
            battery_v: d.f32("battery_v")?,
        };
        d.finish()?;
        Ok(m)
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Odometry(self)
    }
}

impl Record for Detections {
    const KIND: Kind = Kind::Detections;
    const TOPIC: &'static str = services::DETECTIONS.name;
    const TYPE_NAME: &'static str = "sonic::Detections::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Detections::v1",
        "count u32\nitems[count] { pos_m [f32; 2], confidence f32 }\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Detections {
            header,
            count,
            items,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        let n = e.count(*count, MAX_PEOPLE);
        for Detection { pos_m, confidence } in &items[..n] {
            e.f32s(pos_m);
            e.f32(*confidence);
        }
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let header = d.header()?;
        let count = d.count("count", MAX_PEOPLE)?;
        let mut items = [Detection::default(); MAX_PEOPLE];
        for it in &mut items[..count as usize] {
            *it = Detection {
                pos_m: d.f32s("items.pos_m")?,
                confidence: d.f32("items.confidence")?,
            };
        }
        d.finish()?;
        Ok(Detections {
            header,
            count,
            items,
        })
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Detections(Box::new(self))
    }
}

impl Record for Tracks {
    const KIND: Kind = Kind::Tracks;
    const TOPIC: &'static str = services::TRACKS.name;
    const TYPE_NAME: &'static str = "sonic::Tracks::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Tracks::v1",
        "count u32\nitems[count] { id u64, pos_m [f32; 2], vel_mps [f32; 2], radius_m f32, \
         observed u32, reported u32, reserved u32 }\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Tracks {
            header,
            count,
            items,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        let n = e.count(*count, MAX_PEOPLE);
        for Track {
            id,
            pos_m,
            vel_mps,
            radius_m,
            observed,
            reported,
            reserved,
        } in &items[..n]
        {
            e.u64(*id);
            e.f32s(pos_m);
            e.f32s(vel_mps);
            e.f32(*radius_m);
            e.u32(*observed);
            e.u32(*reported);
            e.u32(*reserved);
        }
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let header = d.header()?;
        let count = d.count("count", MAX_PEOPLE)?;
        let mut items = [Track::default(); MAX_PEOPLE];
        for it in &mut items[..count as usize] {
            *it = Track {
                id: d.u64("items.id")?,
                pos_m: d.f32s("items.pos_m")?,
                vel_mps: d.f32s("items.vel_mps")?,
                radius_m: d.f32("items.radius_m")?,
                observed: d.u32("items.observed")?,
                reported: d.u32("items.reported")?,
                reserved: d.u32("items.reserved")?,
            };
        }
        d.finish()?;
        Ok(Tracks {
            header,
            count,
            items,
        })
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Tracks(Box::new(self))
    }
}

impl Record for Predictions {
    const KIND: Kind = Kind::Predictions;
    const TOPIC: &'static str = services::PREDICTIONS.name;
    const TYPE_NAME: &'static str = "sonic::Predictions::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Predictions::v1",
        "count u32\nitems[count] { id u64, pos_m [f32; 2], radius_m f32, reported u32, \
         future_m [[f32; 2]; 5], uncertainty_m [f32; 5] }\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Predictions {
            header,
            count,
            items,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        let n = e.count(*count, MAX_PEOPLE);
        for Prediction {
            id,
            pos_m,
            radius_m,
            reported,
            future_m,
            uncertainty_m,
        } in &items[..n]
        {
            e.u64(*id);
            e.f32s(pos_m);
            e.f32(*radius_m);
            e.u32(*reported);
            for f in future_m {
                e.f32s(f);
            }
            e.f32s(uncertainty_m);
        }
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let header = d.header()?;
        let count = d.count("count", MAX_PEOPLE)?;
        let mut items = [Prediction::default(); MAX_PEOPLE];
        for it in &mut items[..count as usize] {
            let id = d.u64("items.id")?;
            let pos_m = d.f32s("items.pos_m")?;
            let radius_m = d.f32("items.radius_m")?;
            let reported = d.u32("items.reported")?;
            let mut future_m = [[0.0; 2]; PRED_STEPS];
            for f in &mut future_m {
                *f = d.f32s("items.future_m")?;
            }
            *it = Prediction {
                id,
                pos_m,
                radius_m,
                reported,
                future_m,
                uncertainty_m: d.f32s("items.uncertainty_m")?,
            };
        }
        d.finish()?;
        Ok(Predictions {
            header,
            count,
            items,
        })
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Predictions(Box::new(self))
    }
}

impl Record for Decision {
    const KIND: Kind = Kind::Decision;
    const TOPIC: &'static str = services::DECISION.name;
    const TYPE_NAME: &'static str = "sonic::Decision::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Decision::v1",
        "mode u32\nvel_mps [f32; 2]\ngoal_m [f32; 2]\npeople u32\npolicy_ok u32\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Decision {
            header,
            mode,
            vel_mps,
            goal_m,
            people,
            policy_ok,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        e.u32(*mode);
        e.f32s(vel_mps);
        e.f32s(goal_m);
        e.u32(*people);
        e.u32(*policy_ok);
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let m = Decision {
            header: d.header()?,
            mode: d.u32("mode")?,
            vel_mps: d.f32s("vel_mps")?,
            goal_m: d.f32s("goal_m")?,
            people: d.u32("people")?,
            policy_ok: d.u32("policy_ok")?,
        };
        d.finish()?;
        Ok(m)
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Decision(self)
    }
}

impl Record for WheelCommand {
    const KIND: Kind = Kind::Wheels;
    const TOPIC: &'static str = services::WHEELS.name;
    const TYPE_NAME: &'static str = "sonic::WheelCommand::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::WheelCommand::v1",
        "wheels_rad_s [f32; 4]\nbase_vel [f32; 3]\nstop_faults u32\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let WheelCommand {
            header,
            wheels_rad_s,
            base_vel,
            stop_faults,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        e.f32s(wheels_rad_s);
        e.f32s(base_vel);
        e.u32(*stop_faults);
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let m = WheelCommand {
            header: d.header()?,
            wheels_rad_s: d.f32s("wheels_rad_s")?,
            base_vel: d.f32s("base_vel")?,
            stop_faults: d.u32("stop_faults")?,
        };
        d.finish()?;
        Ok(m)
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Wheels(self)
    }
}

impl Record for Command {
    const KIND: Kind = Kind::Command;
    const TOPIC: &'static str = services::COMMAND.name;
    const TYPE_NAME: &'static str = "sonic::Command::v1";
    const LAYOUT: &'static str = layout!("sonic::Command::v1", "kind u32\nxy [f32; 2]\n");

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Command { header, kind, xy } = self;
        let mut e = Enc(out);
        e.header(header);
        e.u32(*kind);
        e.f32s(xy);
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let m = Command {
            header: d.header()?,
            kind: d.u32("kind")?,
            xy: d.f32s("xy")?,
        };
        d.finish()?;
        Ok(m)
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Command(self)
    }
}

impl Record for Health {
    const KIND: Kind = Kind::Health;
    const TOPIC: &'static str = services::HEALTH.name;
    const TYPE_NAME: &'static str = "sonic::Health::v1";
    const LAYOUT: &'static str = layout!(
        "sonic::Health::v1",
        "node u32\nmode u32\nfaults u32\npeople u32\nscan_rate_hz f32\ndecision_rate_hz f32\n\
         stage_count u32\nstages[stage_count] { name [u8; 16], p50_us f32, p99_us f32, \
         max_us f32, count u32, overruns u32 }\n"
    );

    fn header(&self) -> &Header {
        &self.header
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let Health {
            header,
            node,
            mode,
            faults,
            people,
            scan_rate_hz,
            decision_rate_hz,
            stage_count,
            stages,
        } = self;
        let mut e = Enc(out);
        e.header(header);
        e.u32(*node);
        e.u32(*mode);
        e.u32(*faults);
        e.u32(*people);
        e.f32(*scan_rate_hz);
        e.f32(*decision_rate_hz);
        let n = e.count(*stage_count, MAX_STAGES);
        for StageLatency {
            name,
            p50_us,
            p99_us,
            max_us,
            count,
            overruns,
        } in &stages[..n]
        {
            e.0.extend_from_slice(name);
            e.f32(*p50_us);
            e.f32(*p99_us);
            e.f32(*max_us);
            e.u32(*count);
            e.u32(*overruns);
        }
    }
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut d = Dec::new(Self::TYPE_NAME, bytes);
        let header = d.header()?;
        let node = d.u32("node")?;
        let mode = d.u32("mode")?;
        let faults = d.u32("faults")?;
        let people = d.u32("people")?;
        let scan_rate_hz = d.f32("scan_rate_hz")?;
        let decision_rate_hz = d.f32("decision_rate_hz")?;
        let stage_count = d.count("stage_count", MAX_STAGES)?;
        let mut stages = [StageLatency::default(); MAX_STAGES];
        for s in &mut stages[..stage_count as usize] {
            *s = StageLatency {
                name: d.take::<16>("stages.name")?,
                p50_us: d.f32("stages.p50_us")?,
                p99_us: d.f32("stages.p99_us")?,
                max_us: d.f32("stages.max_us")?,
                count: d.u32("stages.count")?,
                overruns: d.u32("stages.overruns")?,
            };
        }
        d.finish()?;
        Ok(Health {
            header,
            node,
            mode,
            faults,
            people,
            scan_rate_hz,
            decision_rate_hz,
            stage_count,
            stages,
        })
    }
    fn into_logged(self) -> LoggedMessage {
        LoggedMessage::Health(Box::new(self))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;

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
        Enc(&mut buf).header(&Header::default());
        Enc(&mut buf).u32(MAX_PEOPLE as u32 + 1);
        let err = Tracks::decode(&buf).unwrap_err();
        assert!(
            matches!(err, DecodeError::Count { field: "count", .. }),
            "{err}"
        );
    }
}
