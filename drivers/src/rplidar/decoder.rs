//! Host-side streaming decoder: bytes from the device in, answers and measurements out.
//!
//! It resynchronises after garbage, bad start/check bits, wrong capsule checksums and truncated
//! frames, and counts each kind of error in [`DecoderStats`]. It never allocates: payloads and
//! partial frames live in fixed buffers inside the decoder.

use super::protocol::{
    ANS_SYNC_1, ANS_SYNC_2, CAPSULE_LEN, Capsule, Descriptor, FULL_TURN_Q6, Measurement,
    SAMPLE_LEN, Sample, SendMode, ans, expand_capsule,
};

/// Largest single answer the decoder keeps (GET_LIDAR_CONF names are the longest, well below this).
pub const MAX_RESPONSE_LEN: usize = 256;

/// What the decoder has seen, including each kind of error.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Bytes fed.
    pub bytes: u64,
    /// Single answers decoded.
    pub responses: u64,
    /// Loop descriptors that started a measurement stream.
    pub streams: u64,
    /// Measurements handed out.
    pub measurements: u64,
    /// Capsules decoded (express).
    pub capsules: u64,
    /// Bytes skipped while looking for a descriptor or a frame boundary.
    pub garbage_bytes: u64,
    /// Descriptors with a reserved send mode, an oversized answer or a stream type this decoder
    /// does not speak.
    pub bad_descriptors: u64,
    /// Standard samples whose start flag and inverse agreed.
    pub bad_start_bits: u64,
    /// Standard samples without their check bit.
    pub bad_check_bits: u64,
    /// Standard samples with an angle beyond a full turn.
    pub bad_angles: u64,
    /// Capsules whose sync nibbles were wrong where a capsule was due.
    pub bad_capsule_sync: u64,
    /// Capsules whose checksum did not match.
    pub bad_checksums: u64,
    /// Frames cut short by a reset of the decoder (the host sent a new command mid-frame).
    pub truncated: u64,
}

impl DecoderStats {
    /// Sum of every error counter.
    pub fn errors(&self) -> u64 {
        self.bad_descriptors
            + self.bad_start_bits
            + self.bad_check_bits
            + self.bad_angles
            + self.bad_capsule_sync
            + self.bad_checksums
            + self.truncated
    }
}

/// Something the decoder recognised.
#[derive(Debug, PartialEq, Eq)]
pub enum Event<'a> {
    /// A single answer (info, health, sample rate, configuration...).
    Response {
        /// Answer data type (one of [`ans`]).
        data_type: u8,
        /// Answer payload.
        payload: &'a [u8],
    },
    /// A loop descriptor: measurements of this type follow.
    StreamStarted {
        /// [`ans::MEASUREMENT`] or [`ans::MEASUREMENT_CAPSULED`].
        data_type: u8,
    },
    /// One measurement of the running stream.
    Measurement(Measurement),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Sync1,
    Sync2,
    Header,
    Payload,
    Standard,
    Capsules,
}

/// The streaming decoder. Feed it whatever the port returns; call [`Decoder::reset`] whenever the
/// host sends a new command, as Slamtec's codec does (`exitLoopMode`).
#[derive(Clone, Debug)]
pub struct Decoder {
    state: State,
    buf: [u8; MAX_RESPONSE_LEN],
    pos: usize,
    expected: usize,
    data_type: u8,
    in_sync: bool,
    prev_capsule: Option<Capsule>,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// A decoder waiting for a descriptor.
    pub fn new() -> Self {
        Self {
            state: State::Sync1,
            buf: [0; MAX_RESPONSE_LEN],
            pos: 0,
            expected: 0,
            data_type: 0,
            in_sync: true,
            prev_capsule: None,
            stats: DecoderStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Whether a measurement stream is running.
    pub fn streaming(&self) -> bool {
        matches!(self.state, State::Standard | State::Capsules)
    }

    /// Forgets any partial frame and the running stream; waits for a new descriptor.
    pub fn reset(&mut self) {
        let partial = match self.state {
            State::Header | State::Payload => true,
            State::Standard | State::Capsules => self.pos > 0,
            State::Sync1 | State::Sync2 => false,
        };
        if partial {
            self.stats.truncated += 1;
        }
        self.state = State::Sync1;
        self.pos = 0;
        self.in_sync = true;
        self.prev_capsule = None;
    }

    /// Decodes `data`, calling `on_event` for every answer and measurement it completes.
    pub fn feed(&mut self, data: &[u8], mut on_event: impl FnMut(Event<'_>)) {
        self.stats.bytes += data.len() as u64;
        for &b in data {
            match self.state {
                State::Sync1 => {
                    if b == ANS_SYNC_1 {
                        self.state = State::Sync2;
                    } else {
                        self.stats.garbage_bytes += 1;
                    }
                }
                State::Sync2 => {
                    if b == ANS_SYNC_2 {
                        self.state = State::Header;
                        self.pos = 0;
                    } else if b == ANS_SYNC_1 {
                        // 0xA5 0xA5 0x5A: the first 0xA5 was noise.
                        self.stats.garbage_bytes += 1;
                    } else {
                        self.stats.garbage_bytes += 2;
                        self.state = State::Sync1;
                    }
                }
                State::Header => {
                    self.buf[self.pos] = b;
                    self.pos += 1;
                    if self.pos == 5 {
                        self.on_header(&mut on_event);
                    }
                }
                State::Payload => {
                    self.buf[self.pos] = b;
                    self.pos += 1;
                    if self.pos == self.expected {
                        self.stats.responses += 1;
                        self.state = State::Sync1;
                        self.pos = 0;
                        on_event(Event::Response {
                            data_type: self.data_type,
                            payload: &self.buf[..self.expected],
                        });
                    }
                }
                State::Standard => self.standard_byte(b, &mut on_event),
                State::Capsules => self.capsule_byte(b, &mut on_event),
            }
        }
    }

    fn on_header(&mut self, on_event: &mut impl FnMut(Event<'_>)) {
        let word = u32::from_le_bytes([self.buf[0], self.buf[1], self.buf[2], self.buf[3]]);
        let data_type = self.buf[4];
        self.pos = 0;
        let Ok(d) = Descriptor::from_word(word, data_type) else {
            self.stats.bad_descriptors += 1;
            self.state = State::Sync1;
            return;
        };
        self.data_type = data_type;
        match (d.mode, data_type, d.len as usize) {
            (SendMode::Loop, ans::MEASUREMENT, SAMPLE_LEN) => {
                self.state = State::Standard;
                self.start_stream(data_type, on_event);
            }
            (SendMode::Loop, ans::MEASUREMENT_CAPSULED, CAPSULE_LEN) => {
                self.state = State::Capsules;
                self.start_stream(data_type, on_event);
            }
            (SendMode::Single, _, 0) => {
                self.stats.responses += 1;
                self.state = State::Sync1;
                on_event(Event::Response {
                    data_type,
                    payload: &[],
                });
            }
            (SendMode::Single, _, n) if n <= MAX_RESPONSE_LEN => {
                self.expected = n;
                self.state = State::Payload;
            }
            _ => {
                self.stats.bad_descriptors += 1;
                self.state = State::Sync1;
            }
        }
    }

    fn start_stream(&mut self, data_type: u8, on_event: &mut impl FnMut(Event<'_>)) {
        self.stats.streams += 1;
        self.in_sync = true;
        self.prev_capsule = None;
        on_event(Event::StreamStarted { data_type });
    }

    /// Counts a framing error once per loss of sync, so one corruption counts once, not once per
    /// byte skipped afterwards.
    fn lose_sync(&mut self, counter: fn(&mut DecoderStats) -> &mut u64) {
        if self.in_sync {
            *counter(&mut self.stats) += 1;
            self.in_sync = false;
        }
    }

    /// Drops the first buffered byte and realigns on the next place a frame could start.
    fn shift(&mut self, prefix_ok: fn(&[u8]) -> bool) {
        let mut off = 1;
        while off < self.pos && !prefix_ok(&self.buf[off..self.pos]) {
            off += 1;
        }
        self.stats.garbage_bytes += off as u64;
        self.buf.copy_within(off..self.pos, 0);
        self.pos -= off;
    }

    fn standard_prefix_ok(b: &[u8]) -> bool {
        Sample::start_bits_ok(b[0]) && b.get(1).is_none_or(|b1| b1 & 1 == 1)
    }

    fn standard_byte(&mut self, b: u8, on_event: &mut impl FnMut(Event<'_>)) {
        self.buf[self.pos] = b;
        self.pos += 1;
        match self.pos {
            1 if !Sample::start_bits_ok(b) => {
                self.lose_sync(|s| &mut s.bad_start_bits);
                self.shift(Self::standard_prefix_ok);
            }
            2 if b & 1 == 0 => {
                self.lose_sync(|s| &mut s.bad_check_bits);
                self.shift(Self::standard_prefix_ok);
            }
            SAMPLE_LEN => {
                let frame = [
                    self.buf[0],
                    self.buf[1],
                    self.buf[2],
                    self.buf[3],
                    self.buf[4],
                ];
                let angle_q6 = u16::from_le_bytes([frame[1], frame[2]]) >> 1;
                if u32::from(angle_q6) >= FULL_TURN_Q6 {
                    self.stats.bad_angles += 1;
                    self.in_sync = false;
                    self.shift(Self::standard_prefix_ok);
                    return;
                }
                self.pos = 0;
                match Sample::decode(&frame) {
                    Ok(s) => {
                        self.in_sync = true;
                        self.stats.measurements += 1;
                        on_event(Event::Measurement(Measurement {
                            start: s.start,
                            quality: s.quality,
                            angle_q6: s.angle_q6,
                            distance_q2: u32::from(s.distance_q2),
                        }));
                    }
                    // Unreachable: the prefix checks above already passed; count it anyway.
                    Err(_) => self.stats.bad_start_bits += 1,
                }
            }
            _ => {}
        }
    }

    fn capsule_prefix_ok(b: &[u8]) -> bool {
        Capsule::sync_ok(b[0], b.get(1).copied())
    }

    fn capsule_byte(&mut self, b: u8, on_event: &mut impl FnMut(Event<'_>)) {
        self.buf[self.pos] = b;
        self.pos += 1;
        if self.pos <= 2 {
            if !Self::capsule_prefix_ok(&self.buf[..self.pos]) {
                self.lose_sync(|s| &mut s.bad_capsule_sync);
                self.shift(Self::capsule_prefix_ok);
            }
            return;
        }
        if self.pos < CAPSULE_LEN {
            return;
        }
        let mut frame = [0u8; CAPSULE_LEN];
        frame.copy_from_slice(&self.buf[..CAPSULE_LEN]);
        match Capsule::decode(&frame) {
            Ok(c) => {
                self.pos = 0;
                self.in_sync = true;
                self.stats.capsules += 1;
                if c.start {
                    // The first capsule after a (re)start: nothing before it belongs to this stream.
                    self.prev_capsule = None;
                }
                if let Some(prev) = self.prev_capsule {
                    let stats = &mut self.stats;
                    expand_capsule(&prev, c.start_angle_q6, |m| {
                        stats.measurements += 1;
                        on_event(Event::Measurement(m));
                    });
                }
                self.prev_capsule = Some(c);
            }
            Err(_) => {
                self.stats.bad_checksums += 1;
                self.in_sync = false;
                // The capsule before a lost one cannot be interpolated: its successor is unknown.
                self.prev_capsule = None;
                self.shift(Self::capsule_prefix_ok);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rplidar::protocol::{Cabin, DeviceInfo, Health};
    use proptest::prelude::*;

    fn collect(dec: &mut Decoder, data: &[u8]) -> (Vec<(u8, Vec<u8>)>, Vec<Measurement>) {
        let mut responses = Vec::new();
        let mut ms = Vec::new();
        dec.feed(data, |e| match e {
            Event::Response { data_type, payload } => responses.push((data_type, payload.to_vec())),
            Event::Measurement(m) => ms.push(m),
            Event::StreamStarted { .. } => {}
        });
        (responses, ms)
    }

    fn standard_stream(samples: &[Sample]) -> Vec<u8> {
        let mut v = Descriptor::STANDARD_SCAN.encode().to_vec();
        for s in samples {
            v.extend_from_slice(&s.encode());
        }
        v
    }

    #[test]
    fn skips_a_banner_then_decodes_answers() {
        let mut dec = Decoder::new();
        let info = DeviceInfo {
            model: 0x18,
            firmware: 0x011D,
            hardware: 7,
            serial: [3; 16],
        };
        let mut data = b"RP LIDAR System.\r\n".to_vec();
        data.extend_from_slice(
            &Descriptor {
                len: 20,
                mode: SendMode::Single,
                data_type: ans::DEVINFO,
            }
            .encode(),
        );
        data.extend_from_slice(&info.encode());
        data.extend_from_slice(
            &Descriptor {
                len: 3,
                mode: SendMode::Single,
                data_type: ans::DEVHEALTH,
            }
            .encode(),
        );
        data.extend_from_slice(
            &Health {
                status: 0,
                error_code: 0,
            }
            .encode(),
        );
        let (r, _) = collect(&mut dec, &data);
        assert_eq!(r.len(), 2);
        assert_eq!(DeviceInfo::decode(&r[0].1), Ok(info));
        assert_eq!(dec.stats().garbage_bytes, 18);
    }

    #[test]
    fn resyncs_after_a_corrupted_sample() {
        let samples: Vec<Sample> = (0..20)
            .map(|i| Sample {
                start: i == 0,
                quality: 40,
                angle_q6: i * 640,
                distance_q2: 4000,
            })
            .collect();
        let mut data = standard_stream(&samples);
        // Clear the check bit of sample 5.
        data[7 + 5 * 5 + 1] &= !1;
        let mut dec = Decoder::new();
        let (_, ms) = collect(&mut dec, &data);
        assert!(ms.len() >= 18, "lost more than two samples: {}", ms.len());
        assert_eq!(ms.last().map(|m| m.angle_q6), Some(19 * 640));
        assert!(dec.stats().bad_check_bits >= 1);
    }

    #[test]
    fn capsules_lose_only_their_neighbours_on_a_bad_checksum() {
        let mut data = Descriptor::EXPRESS_SCAN.encode().to_vec();
        for k in 0..10u16 {
            let c = Capsule {
                start: k == 0,
                start_angle_q6: k * 32 * 64,
                cabins: [Cabin {
                    distance_mm: [1000, 1000],
                    offset_q3: [0, 0],
                }; 16],
            };
            data.extend_from_slice(&c.encode());
        }
        data[7 + 84 * 4 + 40] ^= 0x10;
        let mut dec = Decoder::new();
        let (_, ms) = collect(&mut dec, &data);
        // Capsules 0..9 give 9 interpolated capsules; the bad one (4) removes its own and capsule 3's.
        assert_eq!(ms.len(), 7 * 32);
        assert_eq!(dec.stats().bad_checksums, 1);
    }

    proptest! {
        /// Whatever garbage precedes it and however the bytes are split, a valid stream decodes to
        /// the same measurements.
        #[test]
        fn garbage_and_splits_do_not_change_the_result(
            noise in proptest::collection::vec(any::<u8>(), 0..64),
            split in 0usize..200,
            dists in proptest::collection::vec(0u16..0xFFFF, 1..30),
        ) {
            let samples: Vec<Sample> = dists.iter().enumerate().map(|(i, &d)| Sample {
                start: i == 0, quality: 10, angle_q6: (i as u16) * 700, distance_q2: d,
            }).collect();
            let mut data = noise.clone();
            data.extend_from_slice(&standard_stream(&samples));
            let mut dec = Decoder::new();
            let cut = split.min(data.len());
            let (_, mut a) = collect(&mut dec, &data[..cut]);
            let (_, b) = collect(&mut dec, &data[cut..]);
            a.extend(b);
            // Noise may hide a fake descriptor; then the stream is lost. Otherwise it must match.
            if dec.streaming() && dec.stats().bad_descriptors == 0 && dec.stats().responses == 0 {
                let tail: Vec<u16> = a.iter().map(|m| m.distance_q2 as u16).collect();
                prop_assert!(tail.ends_with(&dists[dists.len().saturating_sub(tail.len())..]));
            }
        }

        /// The decoder never panics on arbitrary input (the fuzz target explores this further).
        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2000)) {
            let mut dec = Decoder::new();
            dec.feed(&data, |_| {});
            prop_assert_eq!(dec.stats().bytes, data.len() as u64);
        }
    }
}
