//! `visionnet info`: what a weights file holds.

use crate::common::{load_model, Failure};
use crate::InfoArgs;

pub fn run(args: &InfoArgs) -> Result<(), Failure> {
    let model = load_model(args.weights.as_deref())?;
    let config = model.config();
    let counts = model.parameter_counts();
    let total: usize = counts.iter().map(|(_, n)| n).sum();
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
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&value).map_err(anyhow::Error::from)?
        );
        return Ok(());
    }
    println!("weights         {source}");
    println!("preset          {}", config.preset);
    println!("format_version  {}", model.format_version());
    println!("config");
    let value = serde_json::to_value(config).map_err(anyhow::Error::from)?;
    if let Some(map) = value.as_object() {
        for (k, v) in map {
            println!("  {k:<14} {v}");
        }
    }
    println!("parameters");
    for (name, n) in &counts {
        println!("  {name:<14} {n}");
    }
    println!("  {:<14} {total}", "total");
    println!("training");
    match model.training().as_object() {
        Some(map) if !map.is_empty() => {
            for (k, v) in map {
                println!("  {k:<14} {v}");
            }
        }
        _ => println!("  {}", model.training()),
    }
    Ok(())
}
