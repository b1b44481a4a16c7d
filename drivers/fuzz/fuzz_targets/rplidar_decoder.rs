//! Fuzzes the RPLIDAR decoder: arbitrary bytes, split at an arbitrary point, with a reset in
//! between (as when the host sends a command mid-stream). It must never panic, every measurement
//! must have an angle below a full turn, and the byte counter must add up.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sonic_drivers::rplidar::protocol::FULL_TURN_Q6;
use sonic_drivers::rplidar::{Decoder, Event};

fuzz_target!(|data: &[u8]| {
    let Some((&ctl, rest)) = data.split_first() else {
        return;
    };
    let cut = (ctl as usize * rest.len()) / 256;
    let mut d = Decoder::new();
    let mut check = |e: Event<'_>| {
        if let Event::Measurement(m) = e {
            assert!(u32::from(m.angle_q6) < FULL_TURN_Q6);
        }
    };
    d.feed(&rest[..cut], &mut check);
    if ctl & 1 == 1 {
        d.reset();
    }
    d.feed(&rest[cut..], &mut check);
    assert_eq!(d.stats().bytes, rest.len() as u64);
});
