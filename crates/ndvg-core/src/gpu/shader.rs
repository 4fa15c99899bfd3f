//! A small WGSL composer: `#import name` pulls in `shaders/name.wgsl` once, and
//! `#ifdef FLAG` / `#ifndef FLAG` / `#else` / `#endif` select code by compile-time flags.
//! Constants come in as WGSL `const` declarations at the top.
//!
//! `#unroll k COUNT` ... `#endunroll` repeats its lines COUNT times (a literal or one of the
//! constants), with `$k` replaced by 0, 1, ...; blocks nest. Software adapters (llvmpipe)
//! do not unroll loops themselves, and a private array indexed by a loop counter becomes a
//! per-lane gather there; unrolled, every index is a constant and the values live in
//! registers.

use crate::error::{NdvgError, Result};

/// Every shader file, embedded at build time so the binary runs from anywhere.
const SOURCES: &[(&str, &str)] = &[
    ("common", include_str!("../../../../shaders/common.wgsl")),
    ("occupancy", include_str!("../../../../shaders/occupancy.wgsl")),
    ("grid_sample", include_str!("../../../../shaders/grid_sample.wgsl")),
    ("grid_ops", include_str!("../../../../shaders/grid_ops.wgsl")),
    ("total_variation", include_str!("../../../../shaders/total_variation.wgsl")),
    ("encoding", include_str!("../../../../shaders/encoding.wgsl")),
    ("mlp_layout", include_str!("../../../../shaders/mlp_layout.wgsl")),
    ("mlp", include_str!("../../../../shaders/mlp.wgsl")),
    ("mlp_subgroups", include_str!("../../../../shaders/mlp_subgroups.wgsl")),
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
    let mut body = String::new();
    let mut imported = Vec::new();
    expand(file, flags, &mut imported, &mut body)?;
    for (name, value) in consts {
        out.push_str(&format!("const {name}: u32 = {value}u;\n"));
    }
    let lines: Vec<&str> = body.lines().collect();
    unroll(file, &lines, consts, &mut out)?;
    Ok(out)
}

/// Expands `#unroll` blocks (see the module comment) of already composed lines.
fn unroll(file: &str, lines: &[&str], consts: &[(&str, u32)], out: &mut String) -> Result<()> {
    let err = |message: String| NdvgError::Shader { file: format!("{file}.wgsl"), message };
    let mut i = 0;
    while i < lines.len() {
        let t = lines[i].trim();
        if t == "#endunroll" {
            return Err(err("#endunroll without #unroll".into()));
        }
        let Some(spec) = t.strip_prefix("#unroll ") else {
            out.push_str(lines[i]);
            out.push('\n');
            i += 1;
            continue;
        };
        let mut words = spec.split_whitespace();
        let (Some(var), Some(count), None) = (words.next(), words.next(), words.next()) else {
            return Err(err(format!("'{t}': expected '#unroll VAR COUNT'")));
        };
        let count = match count.parse::<u32>() {
            Ok(n) => n,
            Err(_) => consts.iter().find(|(n, _)| *n == count).map(|(_, v)| *v).ok_or_else(|| err(format!("'{t}': {count} is neither a number nor a constant")))?,
        };
        // Find the matching #endunroll.
        let (mut depth, mut end) = (1, i + 1);
        while end < lines.len() {
            let e = lines[end].trim();
            if e.starts_with("#unroll ") {
                depth += 1;
            } else if e == "#endunroll" {
                depth -= 1;
                if depth == 0 {
                    break;
                }
            }
            end += 1;
        }
        if depth != 0 {
            return Err(err(format!("'{t}' has no #endunroll")));
        }
        let token = format!("${var}");
        for k in 0..count {
            let copy: Vec<String> = lines[i + 1..end].iter().map(|l| l.replace(&token, &k.to_string())).collect();
            let refs: Vec<&str> = copy.iter().map(String::as_str).collect();
            unroll(file, &refs, consts, out)?;
        }
        i = end + 1;
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    fn unrolled(src: &str, consts: &[(&str, u32)]) -> Result<String> {
        let lines: Vec<&str> = src.lines().collect();
        let mut out = String::new();
        unroll("test", &lines, consts, &mut out)?;
        Ok(out)
    }

    #[test]
    fn unroll_repeats_nested_blocks_with_constants() {
        let out = unrolled("a\n#unroll i 2\n  #unroll k N\nx_$i_$k = $ku;\n  #endunroll\n#endunroll\nb", &[("N", 3)]).unwrap();
        let want = "a\nx_0_0 = 0u;\nx_0_1 = 1u;\nx_0_2 = 2u;\nx_1_0 = 0u;\nx_1_1 = 1u;\nx_1_2 = 2u;\nb\n";
        assert_eq!(out, want);
    }

    #[test]
    fn unroll_zero_times_drops_the_block() {
        assert_eq!(unrolled("a\n#unroll k ZERO\nnever\n#endunroll\nb", &[("ZERO", 0)]).unwrap(), "a\nb\n");
    }

    #[test]
    fn unroll_errors_name_the_problem() {
        let msg = |src: &str| unrolled(src, &[]).unwrap_err().to_string();
        assert!(msg("#unroll k WIDTH\nx\n#endunroll").contains("WIDTH is neither a number nor a constant"));
        assert!(msg("#unroll k 2\nx").contains("has no #endunroll"));
        assert!(msg("x\n#endunroll").contains("#endunroll without #unroll"));
        assert!(msg("#unroll k\nx\n#endunroll").contains("expected '#unroll VAR COUNT'"));
    }
}
