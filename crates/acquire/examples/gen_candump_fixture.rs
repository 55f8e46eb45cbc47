//! Writes `tests/fixtures/passage-200ms.candump`: 183 frames per node (about 200 ms) of the
//! analytic signal of `flatd_acquire::fixture`, framed by `config/flatd-accel.dbc`.
//!
//! Run from the workspace root:
//! `cargo run --release -p flatd-acquire --example gen_candump_fixture`

use std::path::Path;

use flatd_acquire::fixture::{candump_text, generate_frames, FrameGenConfig};
use flatd_acquire::NodeLayouts;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let layouts = NodeLayouts::from_dbc_file(root.join("config/flatd-accel.dbc"))?;
    let cfg = FrameGenConfig::default();
    let frames = generate_frames(&layouts, &cfg);
    let out = root.join("tests/fixtures/passage-200ms.candump");
    std::fs::write(&out, candump_text(&frames, &cfg.iface))?;
    println!("wrote {} frames to {}", frames.len(), out.display());
    Ok(())
}
