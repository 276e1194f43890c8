//! Fixture lookup and small helpers shared by the tests.

use std::path::PathBuf;

/// The `shared/` folder: `$STREAMLINE_SHARED`, else `<workspace root>/../shared`.
pub fn shared_dir() -> PathBuf {
    match std::env::var_os("STREAMLINE_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    }
}

/// Read a fixture under `shared/fixtures/`. Missing: a failure under `CI`, otherwise `None`
/// with a note naming the path looked for (never a silent pass).
pub fn fixture(rel: &str) -> Option<Vec<u8>> {
    let path = shared_dir().join("fixtures").join(rel);
    match std::fs::read(&path) {
        Ok(b) => Some(b),
        Err(e) => {
            if std::env::var_os("CI").is_some() {
                panic!("fixture {} missing under CI: {e}", path.display());
            }
            eprintln!(
                "SKIPPED: fixture {} not found ({e}); set STREAMLINE_SHARED",
                path.display()
            );
            None
        }
    }
}

/// A NatNet fixture of the Motive 2.1 / NatNet 3.0 session.
pub fn natnet(name: &str) -> Option<Vec<u8>> {
    fixture(&format!("natnet/motive-2.1-natnet-3.0/{name}"))
}

/// Whether `a` and `b` agree within `tol`.
pub fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Assert that `got` is within `tol` of `want`, naming `what`.
#[track_caller]
pub fn assert_close(what: &str, got: f64, want: f64, tol: f64) {
    assert!(
        close(got, want, tol),
        "{what}: got {got}, want {want} (tolerance {tol})"
    );
}
