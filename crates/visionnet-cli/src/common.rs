//! What the subcommands share: the failure type and its exit code, weights loading, atomic
//! output.

use std::io::Write;
use std::path::{Path, PathBuf};

use visionnet_core::model::VisionNet;
use visionnet_core::separation::Clearance;

/// The built-in weights (see `--help`).
pub const BUILTIN_WEIGHTS: &[u8] = include_bytes!("../../../weights/visionnet-compact.safetensors");
pub const BUILTIN_NAME: &str = "<built-in visionnet-compact>";

/// An error with the exit code it maps to: 2 for bad input or usage, 1 otherwise.
pub struct Failure {
    pub error: anyhow::Error,
    pub code: u8,
}

impl Failure {
    pub fn input(error: impl Into<anyhow::Error>) -> Self {
        Self {
            error: error.into(),
            code: 2,
        }
    }
}

impl From<anyhow::Error> for Failure {
    fn from(error: anyhow::Error) -> Self {
        Self { error, code: 1 }
    }
}

/// Marks an error as bad input (exit code 2).
pub trait InputContext<T> {
    fn bad_input(self) -> Result<T, Failure>;
}

impl<T, E: Into<anyhow::Error>> InputContext<T> for Result<T, E> {
    fn bad_input(self) -> Result<T, Failure> {
        self.map_err(Failure::input)
    }
}

/// Loads the given weights file, or the built-in weights.
pub fn load_model(path: Option<&Path>) -> Result<VisionNet, Failure> {
    match path {
        Some(p) => VisionNet::from_file(p).bad_input(),
        None => VisionNet::from_bytes(BUILTIN_WEIGHTS, BUILTIN_NAME)
            .map_err(|e| Failure::from(anyhow::Error::new(e).context("built-in weights"))),
    }
}

/// The `--clearance M` flag, where given: `Some(None)` for 0 (the predictions left as
/// predicted), `Some(Some(M))` for a positive distance, an input error for anything else.
fn clearance_flag(flag: Option<f64>) -> Result<Option<Option<f64>>, Failure> {
    match flag {
        None => Ok(None),
        Some(0.0) => Ok(Some(None)),
        Some(c) if c.is_finite() && c > 0.0 => Ok(Some(Some(c))),
        Some(c) => Err(Failure::input(anyhow::anyhow!(
            "--clearance {c}: must be a distance in metres, positive (or 0: none)"
        ))),
    }
}

/// The clearance to keep the predictions apart by: `own` (a weights file's setting) without
/// the flag, none for `--clearance 0`, and for `--clearance M` the distance `M` with `own`'s
/// rule of who holds their place (a baseline, which has none: every target gives way; `dt`
/// its step).
pub fn clearance_of(
    flag: Option<f64>,
    own: Option<Clearance>,
    dt: f64,
) -> Result<Option<Clearance>, Failure> {
    Ok(match clearance_flag(flag)? {
        None => own,
        Some(None) => None,
        Some(Some(d)) => Some(own.map_or(Clearance::plain(d, dt), |c| c.at(d))),
    })
}

/// Writes `text` to standard output; a closed pipe (`| head`) is not an error worth a message.
pub fn print_stdout(text: &str) -> Result<(), Failure> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(anyhow::Error::new(e)
            .context("writing standard output")
            .into()),
        _ => Ok(()),
    }
}

/// Checks that `path` can be an output file: its folder exists and it is not a folder.
/// Run before the work, so that a bad `--out` fails at once (exit code 2).
pub fn check_output_path(path: &Path) -> Result<(), Failure> {
    let dir = folder_of(path);
    if !dir.is_dir() {
        return Err(Failure::input(anyhow::anyhow!(
            "{}: cannot write: the folder {} does not exist",
            path.display(),
            dir.display()
        )));
    }
    if path.is_dir() {
        return Err(Failure::input(anyhow::anyhow!(
            "{}: cannot write: it is a folder",
            path.display()
        )));
    }
    Ok(())
}

fn folder_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder, then renames it,
/// so that a reader never sees a half-written file and a failure leaves `path` as it was
/// (the temporary file is removed). Errors name `path`; one that comes from the path itself
/// (a missing folder, no permission) is bad input (exit code 2).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Failure> {
    use std::io::ErrorKind;
    check_output_path(path)?;
    let dir = folder_of(path);
    let Some(name) = path.file_name() else {
        return Err(Failure::input(anyhow::anyhow!(
            "{}: not a file name",
            path.display()
        )));
    };
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let fail = |what: &str, e: std::io::Error| {
        let bad_path = matches!(e.kind(), ErrorKind::NotFound | ErrorKind::PermissionDenied);
        let error = anyhow::anyhow!("{}: {what}: {e}", path.display());
        if bad_path {
            Failure::input(error)
        } else {
            Failure::from(error)
        }
    };
    let result = (|| -> Result<(), Failure> {
        let mut file = std::fs::File::create(&tmp).map_err(|e| fail("cannot create", e))?;
        // A replaced file keeps its permissions.
        if let Ok(meta) = std::fs::metadata(path) {
            let _ = file.set_permissions(meta.permissions());
        }
        file.write_all(bytes)
            .and_then(|()| file.sync_all())
            .map_err(|e| fail("cannot write", e))?;
        std::fs::rename(&tmp, path).map_err(|e| fail("cannot rename into place", e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
