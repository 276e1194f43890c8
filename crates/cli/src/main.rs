//! The `streamline` binary.

fn main() {
    println!("streamline");
}
