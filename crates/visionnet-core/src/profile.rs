//! Per-stage wall time of the forward pass, for finding where the time goes.
//!
//! Compiled in only with the `profile` feature; without it [`stage!`](crate::stage) is the
//! bare expression and nothing is recorded. With it, every stage adds its elapsed time under
//! its name, across threads; [`take`] returns and clears the totals.
//!
//! ```text
//! cargo run --release --features profile --example bench_predict -- stages <weights> <inputs> <threads> <iters>
//! ```

#[cfg(feature = "profile")]
static TOTALS: std::sync::Mutex<Vec<(String, std::time::Duration, usize)>> =
    std::sync::Mutex::new(Vec::new());

/// Adds `elapsed` to the total of stage `name`.
#[cfg(feature = "profile")]
pub fn record(name: impl Into<String>, elapsed: std::time::Duration) {
    let name = name.into();
    let mut totals = TOTALS.lock().unwrap_or_else(|e| e.into_inner());
    match totals.iter_mut().find(|e| e.0 == name) {
        Some(e) => {
            e.1 += elapsed;
            e.2 += 1;
        }
        None => totals.push((name, elapsed, 1)),
    }
}

/// The stages recorded since the last call, in first-seen order: `(name, total, calls)`.
/// Empty without the `profile` feature.
pub fn take() -> Vec<(String, std::time::Duration, usize)> {
    #[cfg(feature = "profile")]
    {
        std::mem::take(&mut *TOTALS.lock().unwrap_or_else(|e| e.into_inner()))
    }
    #[cfg(not(feature = "profile"))]
    {
        Vec::new()
    }
}

/// `stage!(name, expr)`: evaluates `expr`, recording its wall time under `name` when the
/// `profile` feature is on.
#[macro_export]
macro_rules! stage {
    ($name:expr, $e:expr) => {{
        #[cfg(feature = "profile")]
        let start = std::time::Instant::now();
        let value = $e;
        #[cfg(feature = "profile")]
        $crate::profile::record($name, start.elapsed());
        value
    }};
}
