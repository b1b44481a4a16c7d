//! Pure pipeline stages of sonicd. Each stage is a plain struct: `new(&Config)`, then
//! `step(&mut self, &In, &mut Out)`; no I/O, no clock reads, no allocation after construction.

pub mod scan;

pub use scan::{MAX_SCAN_POINTS, Scan, ScanPoint};
