//! Fuzzes the ROSMASTER frame decoder and report parser: never panics, counters add up.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sonic_drivers::rosmaster::protocol::{FrameDecoder, ID_TO_HOST, Report};

fuzz_target!(|data: &[u8]| {
    let mut d = FrameDecoder::new(ID_TO_HOST);
    let mut frames = 0u64;
    d.feed(data, |f, p| {
        frames += 1;
        if let Ok(Some(r)) = Report::parse(f, p) {
            // What parses re-encodes to a frame that parses the same.
            let bytes = r.encode();
            let mut again = FrameDecoder::new(ID_TO_HOST);
            let mut same = false;
            again.feed(&bytes, |f2, p2| same = Report::parse(f2, p2) == Ok(Some(r)));
            assert!(same);
        }
    });
    assert_eq!(d.stats().frames, frames);
    assert_eq!(d.stats().bytes, data.len() as u64);
});
