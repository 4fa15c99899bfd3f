//! A small WGSL composer: `#import name` pulls in `shaders/name.wgsl` once, and
//! `#ifdef FLAG` / `#ifndef FLAG` / `#else` / `#endif` select code by compile-time flags.
//! Constants come in as WGSL `const` declarations at the top: the kernel's own, and the
//! shared row widths of [`crate::shared::rows`] in every shader.
//!
//! `#unroll k COUNT` ... `#endunroll` repeats its lines COUNT times (a literal or one of the
//! constants), with `$k` replaced by 0, 1, ...; blocks nest. Software adapters (llvmpipe)
//! do not unroll loops themselves, and a private array indexed by a loop counter becomes a
//! per-lane gather there; unrolled, every index is a constant and the values live in
//! registers.
//!
//! `#macro NAME P1 P2 ...` ... `#endmacro` defines a block of lines, and `#expand NAME A1 A2
//! ...` pastes it with every `$P1` replaced by `A1` and so on (arguments are single words;
//! parameter names are upper case so they never clash with `#unroll` variables). A macro
//! may expand others. Kernels use them for code that differs only in an unroll count,
//! such as one layer of a fused MLP for two input widths.

use crate::error::{NdvgError, Result};

/// Every shader file, embedded at build time so the binary runs from anywhere.
const SOURCES: &[(&str, &str)] = &[
    ("common", include_str!("../../../../shaders/common.wgsl")),
    (
        "occupancy",
        include_str!("../../../../shaders/occupancy.wgsl"),
    ),
    (
        "grid_sample",
        include_str!("../../../../shaders/grid_sample.wgsl"),
    ),
    (
        "grid_ops",
        include_str!("../../../../shaders/grid_ops.wgsl"),
    ),
    (
        "total_variation",
        include_str!("../../../../shaders/total_variation.wgsl"),
    ),
    (
        "encoding",
        include_str!("../../../../shaders/encoding.wgsl"),
    ),
    (
        "mlp_layout",
        include_str!("../../../../shaders/mlp_layout.wgsl"),
    ),
    ("mlp", include_str!("../../../../shaders/mlp.wgsl")),
    (
        "mlp_subgroups",
        include_str!("../../../../shaders/mlp_subgroups.wgsl"),
    ),
    (
        "mlp_tiled",
        include_str!("../../../../shaders/mlp_tiled.wgsl"),
    ),
    ("adam", include_str!("../../../../shaders/adam.wgsl")),
    ("scan", include_str!("../../../../shaders/scan.wgsl")),
    ("counts", include_str!("../../../../shaders/counts.wgsl")),
    ("rays", include_str!("../../../../shaders/rays.wgsl")),
    (
        "composite",
        include_str!("../../../../shaders/composite.wgsl"),
    ),
    ("ndvg", include_str!("../../../../shaders/ndvg.wgsl")),
    ("losses", include_str!("../../../../shaders/losses.wgsl")),
];

/// The raw text of shader `name` (`shaders/<name>.wgsl`), before composition.
pub fn shader_source(name: &str) -> Result<&'static str> {
    source(name)
}

/// Kernel development: with `NDVG_SHADER_DIR` set, shaders are read from that folder at run
/// time instead of the copies embedded at build time, so a WGSL edit needs no rebuild.
fn source(name: &str) -> Result<&'static str> {
    if let Some(dir) = std::env::var_os("NDVG_SHADER_DIR") {
        let path = std::path::Path::new(&dir).join(format!("{name}.wgsl"));
        let text = std::fs::read_to_string(&path).map_err(|e| NdvgError::Shader {
            file: path.display().to_string(),
            message: format!("NDVG_SHADER_DIR is set but the file cannot be read: {e}"),
        })?;
        // Leaked on purpose: a development switch, read once per pipeline.
        return Ok(Box::leak(text.into_boxed_str()));
    }
    SOURCES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
        .ok_or_else(|| NdvgError::Shader {
            file: format!("{name}.wgsl"),
            message: "no such shader".into(),
        })
}

/// Returns the full WGSL text of `file` with its imports, constants and flags resolved.
pub fn compose_shader(file: &str, consts: &[(&str, u32)], flags: &[&str]) -> Result<String> {
    let mut out = String::new();
    let mut body = String::new();
    let mut imported = Vec::new();
    expand(file, flags, &mut imported, &mut body)?;
    for (name, value) in crate::shared::rows::ALL.iter().chain(consts) {
        out.push_str(&format!("const {name}: u32 = {value}u;\n"));
    }
    let lines: Vec<&str> = body.lines().collect();
    let expanded = expand_macros(file, &lines)?;
    let lines: Vec<&str> = expanded.lines().collect();
    unroll(file, &lines, consts, &mut out)?;
    Ok(out)
}

struct Macro {
    name: String,
    params: Vec<String>,
    body: Vec<String>,
}

/// Collects `#macro` blocks and replaces each `#expand` line with its macro's body (see the
/// module comment).
fn expand_macros(file: &str, lines: &[&str]) -> Result<String> {
    let err = |message: String| NdvgError::Shader {
        file: format!("{file}.wgsl"),
        message,
    };
    let mut macros: Vec<Macro> = Vec::new();
    let mut rest: Vec<&str> = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let t = lines[i].trim();
        if t == "#endmacro" {
            return Err(err("#endmacro without #macro".into()));
        }
        let Some(spec) = t.strip_prefix("#macro ") else {
            rest.push(lines[i]);
            i += 1;
            continue;
        };
        let mut words = spec.split_whitespace().map(str::to_string);
        let name = words
            .next()
            .ok_or_else(|| err(format!("'{t}': expected '#macro NAME PARAMS...'")))?;
        let params: Vec<String> = words.collect();
        if let Some(p) = params
            .iter()
            .find(|p| p.chars().any(|c| c.is_ascii_lowercase()))
        {
            return Err(err(format!("'{t}': parameter {p} must be upper case")));
        }
        let end = (i + 1..lines.len())
            .find(|&e| lines[e].trim() == "#endmacro")
            .ok_or_else(|| err(format!("'{t}' has no #endmacro")))?;
        if let Some(inner) = lines[i + 1..end]
            .iter()
            .find(|l| l.trim().starts_with("#macro "))
        {
            return Err(err(format!("'{}': macros do not nest", inner.trim())));
        }
        if macros.iter().any(|m| m.name == name) {
            return Err(err(format!("macro {name} is defined twice")));
        }
        macros.push(Macro {
            name,
            params,
            body: lines[i + 1..end].iter().map(|l| l.to_string()).collect(),
        });
        i = end + 1;
    }
    let mut out = String::new();
    for line in rest {
        paste(&err, &macros, line, 0, &mut out)?;
    }
    Ok(out)
}

fn paste(
    err: &dyn Fn(String) -> NdvgError,
    macros: &[Macro],
    line: &str,
    depth: u32,
    out: &mut String,
) -> Result<()> {
    let t = line.trim();
    let Some(call) = t.strip_prefix("#expand ") else {
        out.push_str(line);
        out.push('\n');
        return Ok(());
    };
    if depth > 16 {
        return Err(err(format!(
            "'{t}': macros expand each other more than 16 deep"
        )));
    }
    let mut words = call.split_whitespace();
    let name = words.next().unwrap_or_default();
    let m = macros
        .iter()
        .find(|m| m.name == name)
        .ok_or_else(|| err(format!("'{t}': no macro named {name}")))?;
    let args: Vec<&str> = words.collect();
    if args.len() != m.params.len() {
        return Err(err(format!(
            "'{t}': {name} takes {} arguments ({}), got {}",
            m.params.len(),
            m.params.join(" "),
            args.len()
        )));
    }
    // Longest parameter first, so that $AB is replaced before $A.
    let mut order: Vec<usize> = (0..args.len()).collect();
    order.sort_by_key(|&k| std::cmp::Reverse(m.params[k].len()));
    for body_line in &m.body {
        let mut l = body_line.clone();
        for &k in &order {
            l = l.replace(&format!("${}", m.params[k]), args[k]);
        }
        paste(err, macros, &l, depth + 1, out)?;
    }
    Ok(())
}

/// Expands `#unroll` blocks (see the module comment) of already composed lines.
fn unroll(file: &str, lines: &[&str], consts: &[(&str, u32)], out: &mut String) -> Result<()> {
    let err = |message: String| NdvgError::Shader {
        file: format!("{file}.wgsl"),
        message,
    };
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
            Err(_) => consts
                .iter()
                .find(|(n, _)| *n == count)
                .map(|(_, v)| *v)
                .ok_or_else(|| err(format!("'{t}': {count} is neither a number nor a constant")))?,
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
            let copy: Vec<String> = lines[i + 1..end]
                .iter()
                .map(|l| l.replace(&token, &k.to_string()))
                .collect();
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
    let err = |line: usize, message: &str| NdvgError::Shader {
        file: format!("{file}.wgsl:{line}"),
        message: message.into(),
    };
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
            let top = stack
                .last_mut()
                .ok_or_else(|| err(i + 1, "#else without #ifdef"))?;
            top.0 = !top.0;
        } else if t == "#endif" {
            stack
                .pop()
                .ok_or_else(|| err(i + 1, "#endif without #ifdef"))?;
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
        let out = unrolled(
            "a\n#unroll i 2\n  #unroll k N\nx_$i_$k = $ku;\n  #endunroll\n#endunroll\nb",
            &[("N", 3)],
        )
        .unwrap();
        let want =
            "a\nx_0_0 = 0u;\nx_0_1 = 1u;\nx_0_2 = 2u;\nx_1_0 = 0u;\nx_1_1 = 1u;\nx_1_2 = 2u;\nb\n";
        assert_eq!(out, want);
    }

    #[test]
    fn unroll_zero_times_drops_the_block() {
        assert_eq!(
            unrolled("a\n#unroll k ZERO\nnever\n#endunroll\nb", &[("ZERO", 0)]).unwrap(),
            "a\nb\n"
        );
    }

    #[test]
    fn macros_paste_arguments_and_expand_each_other() {
        let src = "#macro ROW NAME W\nlet $NAME = $W;\n#endmacro\n#macro TWO A AB\n#expand ROW a_$AB $A\n#expand ROW b $AB\n#endmacro\nx\n#expand TWO 1 2\ny";
        let lines: Vec<&str> = src.lines().collect();
        assert_eq!(
            expand_macros("test", &lines).unwrap(),
            "x\nlet a_2 = 1;\nlet b = 2;\ny\n"
        );
    }

    #[test]
    fn macro_errors_name_the_problem() {
        let msg = |src: &str| {
            expand_macros("test", &src.lines().collect::<Vec<_>>())
                .unwrap_err()
                .to_string()
        };
        assert!(msg("#expand NOPE 1").contains("no macro named NOPE"));
        assert!(
            msg("#macro M A\nx\n#endmacro\n#expand M").contains("M takes 1 arguments (A), got 0")
        );
        assert!(msg("#macro M a\nx\n#endmacro").contains("parameter a must be upper case"));
        assert!(msg("#macro M A\nx").contains("has no #endmacro"));
        assert!(msg("#macro M\n#expand M\n#endmacro\n#expand M").contains("more than 16 deep"));
    }

    #[test]
    fn unroll_errors_name_the_problem() {
        let msg = |src: &str| unrolled(src, &[]).unwrap_err().to_string();
        assert!(msg("#unroll k WIDTH\nx\n#endunroll")
            .contains("WIDTH is neither a number nor a constant"));
        assert!(msg("#unroll k 2\nx").contains("has no #endunroll"));
        assert!(msg("x\n#endunroll").contains("#endunroll without #unroll"));
        assert!(msg("#unroll k\nx\n#endunroll").contains("expected '#unroll VAR COUNT'"));
    }
}
