//! A small WGSL composer: `#import name` pulls in `shaders/name.wgsl` once, and
//! `#ifdef FLAG` / `#ifndef FLAG` / `#else` / `#endif` select code by compile-time flags.
//! Constants come in as WGSL `const` declarations at the top.

use crate::error::{NdvgError, Result};

/// Every shader file, embedded at build time so the binary runs from anywhere.
const SOURCES: &[(&str, &str)] = &[
    ("common", include_str!("../../../../shaders/common.wgsl")),
    ("occupancy", include_str!("../../../../shaders/occupancy.wgsl")),
    ("grid_sample", include_str!("../../../../shaders/grid_sample.wgsl")),
    ("grid_ops", include_str!("../../../../shaders/grid_ops.wgsl")),
    ("total_variation", include_str!("../../../../shaders/total_variation.wgsl")),
    ("encoding", include_str!("../../../../shaders/encoding.wgsl")),
    ("mlp", include_str!("../../../../shaders/mlp.wgsl")),
    ("adam", include_str!("../../../../shaders/adam.wgsl")),
    ("scan", include_str!("../../../../shaders/scan.wgsl")),
    ("rays", include_str!("../../../../shaders/rays.wgsl")),
    ("composite", include_str!("../../../../shaders/composite.wgsl")),
    ("ndvg", include_str!("../../../../shaders/ndvg.wgsl")),
];

fn source(name: &str) -> Result<&'static str> {
    SOURCES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
        .ok_or_else(|| NdvgError::Shader { file: format!("{name}.wgsl"), message: "no such shader".into() })
}

/// Returns the full WGSL text of `file` with its imports, constants and flags resolved.
pub fn compose_shader(file: &str, consts: &[(&str, u32)], flags: &[&str]) -> Result<String> {
    let mut out = String::new();
    for (name, value) in consts {
        out.push_str(&format!("const {name}: u32 = {value}u;\n"));
    }
    let mut imported = Vec::new();
    expand(file, flags, &mut imported, &mut out)?;
    Ok(out)
}

fn expand(file: &str, flags: &[&str], imported: &mut Vec<String>, out: &mut String) -> Result<()> {
    if imported.iter().any(|f| f == file) {
        return Ok(());
    }
    imported.push(file.to_string());
    let err = |line: usize, message: &str| NdvgError::Shader { file: format!("{file}.wgsl:{line}"), message: message.into() };
    // Stack of (this branch active, an enclosing branch active).
    let mut stack: Vec<(bool, bool)> = Vec::new();
    let active = |stack: &Vec<(bool, bool)>| stack.iter().all(|(a, _)| *a);
    for (i, line) in source(file)?.lines().enumerate() {
        let t = line.trim();
        if let Some(flag) = t.strip_prefix("#ifdef ") {
            let outer = active(&stack);
            stack.push((flags.contains(&flag.trim()), outer));
        } else if let Some(flag) = t.strip_prefix("#ifndef ") {
            let outer = active(&stack);
            stack.push((!flags.contains(&flag.trim()), outer));
        } else if t == "#else" {
            let top = stack.last_mut().ok_or_else(|| err(i + 1, "#else without #ifdef"))?;
            top.0 = !top.0;
        } else if t == "#endif" {
            stack.pop().ok_or_else(|| err(i + 1, "#endif without #ifdef"))?;
        } else if let Some(name) = t.strip_prefix("#import ") {
            if active(&stack) {
                expand(name.trim(), flags, imported, out)?;
            }
        } else if active(&stack) {
            out.push_str(line);
            out.push('\n');
        }
    }
    if !stack.is_empty() {
        return Err(err(0, "unterminated #ifdef"));
    }
    Ok(())
}
