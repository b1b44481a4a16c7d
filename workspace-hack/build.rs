//! Empty: cargo resolves `[build-dependencies]` only for a package with a build script, and those
//! dependencies carry the host-side features (see Cargo.toml).

fn main() {}
