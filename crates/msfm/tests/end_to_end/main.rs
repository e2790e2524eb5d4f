//! The binary's end-to-end tests, one test target: each module runs the real `msfm` (and the
//! Python clients where a world needs them) and checks what it leaves on disk. One target links
//! once and lets the harness run tests from every module side by side.

mod cli;
mod common;
#[cfg(feature = "wgpu")]
mod gpu;
mod lerobot;
mod pusht;
mod reliability;
mod serve;
mod sim;
mod square;
mod study;
