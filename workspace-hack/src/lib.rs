//! Intentionally empty: this crate exists for its `Cargo.toml` (see there), which makes every
//! member of the workspace resolve the same features of the dependencies they share.
