//! Helpers shared by the acquisition integration tests: the example site, temporary paths,
//! seeded signals and generated frame logs.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use flatd_acquire::fixture::{generate_frames, FrameGenConfig, GenFrame};
use flatd_acquire::{NodeLayouts, SampleSource, SourceError};
use flatd_types::{SampleBlock, Site, N_CHANNELS};
use rand::{Rng, SeedableRng};

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn site() -> Site {
    Site::from_file(root().join("config/site-example.toml")).expect("example site")
}

pub fn layouts() -> NodeLayouts {
    NodeLayouts::from_dbc_file(root().join("config/flatd-accel.dbc")).expect("shipped DBC")
}

pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flatd-acq-it-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// Seeded noise-like channels, m/s^2.
pub fn random_channels(n: usize, seed: u64) -> [Vec<f32>; N_CHANNELS] {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    std::array::from_fn(|_| (0..n).map(|_| rng.random_range(-500.0f32..500.0)).collect())
}

pub fn drain(src: &mut dyn SampleSource) -> (Vec<SampleBlock>, Option<SourceError>) {
    let mut v = Vec::new();
    loop {
        match src.next_block() {
            Ok(Some(b)) => v.push(b),
            Ok(None) => return (v, None),
            Err(e) => return (v, Some(e)),
        }
    }
}

pub fn concat(blocks: &[SampleBlock], c: usize) -> Vec<f32> {
    blocks
        .iter()
        .flat_map(|b| b.channels[c].iter().copied())
        .collect()
}

pub fn frames(n_per_node: u32) -> Vec<GenFrame> {
    let cfg = FrameGenConfig {
        frames_per_node: n_per_node,
        ..FrameGenConfig::default()
    };
    generate_frames(&layouts(), &cfg)
}

/// Bits of a float slice, so that NaN compares equal to NaN.
pub fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}
