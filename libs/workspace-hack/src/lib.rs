//! No code. This crate's dependencies ask the bins' build for the features the tests' build
//! would add to shared dependencies (see its `Cargo.toml`), so that `cargo test --workspace`
//! after `cargo build --workspace --bins` compiles only what the tests add.
