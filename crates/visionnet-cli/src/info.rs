//! `visionnet info`: what a weights file holds.

use visionnet_core::kernels::isa;

use std::fmt::Write as _;

use crate::common::{load_model, print_stdout, Failure};

/// `avx2 (the CPU's level; VISIONNET_ISA unset)`, or what capped it.
fn kernels_line() -> String {
    let (level, cpu) = (isa::level(), isa::detected());
    let asked = match isa::requested().ok().flatten() {
        None => format!("{} unset", isa::ENV),
        Some(a) if a > cpu => format!("{}={a}, above the CPU's", isa::ENV),
        Some(a) => format!("{}={a}", isa::ENV),
    };
    if level == cpu {
        format!("{level} (the CPU's level; {asked})")
    } else {
        format!("{level} (the CPU supports {cpu}; {asked})")
    }
}
use crate::InfoArgs;

pub fn run(args: &InfoArgs) -> Result<(), Failure> {
    let mut out = String::new();
    let model = load_model(args.weights.as_deref())?;
    let config = model.config();
    let counts = model.parameter_counts();
    let total: usize = counts.iter().map(|(_, n)| n).sum();
    let plan = model.kernel_plan().map_err(anyhow::Error::from)?;
    let source = args
        .weights
        .as_ref()
        .map_or(crate::common::BUILTIN_NAME.to_string(), |p| {
            p.display().to_string()
        });
    if args.json {
        let parameters: serde_json::Map<String, serde_json::Value> = counts
            .iter()
            .map(|(k, n)| (k.clone(), serde_json::Value::from(*n)))
            .collect();
        let value = serde_json::json!({
            "weights": source,
            "preset": config.preset,
            "format_version": model.format_version(),
            "config": serde_json::to_value(config).map_err(anyhow::Error::from)?,
            "parameters": parameters,
            "parameters_total": total,
            "training": model.training(),
            "kernels": {
                "level": isa::level().name(),
                "cpu": isa::detected().name(),
                "requested": isa::requested().ok().flatten().map(|i| i.name()),
                "plan": plan.iter().map(|p| serde_json::json!({
                    "layer": p.layer,
                    "shape": p.shape,
                    "input": [p.input.0, p.input.1],
                    "algorithm": p.algorithm,
                })).collect::<Vec<_>>(),
            },
        });
        let _ = writeln!(
            out,
            "{}",
            serde_json::to_string_pretty(&value).map_err(anyhow::Error::from)?
        );
        return print_stdout(&out);
    }
    let _ = writeln!(out, "weights         {source}");
    let _ = writeln!(out, "preset          {}", config.preset);
    let _ = writeln!(out, "format_version  {}", model.format_version());
    let _ = writeln!(out, "kernels         {}", kernels_line());
    let _ = writeln!(out, "config");
    let value = serde_json::to_value(config).map_err(anyhow::Error::from)?;
    if let Some(map) = value.as_object() {
        for (k, v) in map {
            let _ = writeln!(out, "  {k:<14} {v}");
        }
    }
    let _ = writeln!(out, "parameters");
    for (name, n) in &counts {
        let _ = writeln!(out, "  {name:<14} {n}");
    }
    let _ = writeln!(out, "  {:<14} {total}", "total");
    let _ = writeln!(out, "training");
    match model.training().as_object() {
        Some(map) if !map.is_empty() => {
            for (k, v) in map {
                let _ = writeln!(out, "  {k:<14} {v}");
            }
        }
        _ => {
            let _ = writeln!(out, "  {}", model.training());
        }
    }
    let _ = writeln!(
        out,
        "kernel plan (at {}, on the {}-cell grid)",
        isa::level(),
        config.grid
    );
    let width = plan.iter().map(|p| p.layer.len()).max().unwrap_or(0);
    let shape_width = plan.iter().map(|p| p.shape.len()).max().unwrap_or(0);
    for p in &plan {
        let input = format!("{}x{}", p.input.0, p.input.1);
        let _ = writeln!(
            out,
            "  {:<width$}  {:<shape_width$}  {input:>7}  {}",
            p.layer, p.shape, p.algorithm
        );
    }
    print_stdout(&out)
}
