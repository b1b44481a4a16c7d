//! Fuzzes the log reader: arbitrary bytes as a log file, read as `sonicd replay` reads it (the
//! run metadata, then every raw message) and copied as `sonicd recover` copies it. It must never
//! panic or abort; every error must be one line. Seed it with real recordings
//! (`sonicd --sim --episodes 1 --record corpus/seeds/run.mcap`; docs/recorder.md lists the seeds
//! and the figures of a run). `TMPDIR=/dev/shm` keeps the per-input files off the disk.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sonicd::record::{read_log, read_metadata, recover};

fuzz_target!(|data: &[u8]| {
    let dir = std::env::temp_dir().join(format!("sonicd-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (log, copy) = (dir.join("in.mcap"), dir.join("out.mcap"));
    std::fs::write(&log, data).unwrap();
    let one_line = |e: &dyn std::fmt::Display| assert!(!e.to_string().contains('\n'), "{e}");
    if let Err(e) = read_metadata(&log, "sonicd") {
        one_line(&e);
    }
    match read_log(&log) {
        Ok(reader) => {
            for m in reader {
                if let Err(e) = m {
                    one_line(&e);
                }
            }
        }
        Err(e) => one_line(&e),
    }
    if let Err(e) = recover(&log, &copy) {
        one_line(&e);
    }
});
