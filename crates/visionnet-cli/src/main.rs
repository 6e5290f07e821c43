//! `visionnet`: command-line front of the VisionNet engine.
fn main() {
    println!("visionnet {}", env!("CARGO_PKG_VERSION"));
}
