//! The Rust<->WGSL contract: every uniform struct generated from the shaders
//! (`ndvg_core::kernels::uniforms`, build.rs) has the size, members and offsets of the WGSL
//! struct it fills (reflected with naga here), and every uniform a shader declares has one.
use ndvg_core::gpu::shader_source;

/// The text of `struct NAME { ... }` in `source`.
fn struct_text<'a>(source: &'a str, name: &str) -> Option<&'a str> {
    let start = source.find(&format!("struct {name} {{"))?;
    let end = start + source[start..].find('}')? + 1;
    Some(&source[start..end])
}

/// (size, [(member, offset)]) of WGSL struct `name`, as naga lays it out for a uniform.
fn reflect(source: &str, name: &str) -> (u32, Vec<(String, u32)>) {
    let text = struct_text(source, name).unwrap_or_else(|| panic!("no struct {name}"));
    let module = naga::front::wgsl::parse_str(&format!(
        "{text}\n@group(0) @binding(0) var<uniform> u: {name};\n"
    ))
    .unwrap_or_else(|e| panic!("struct {name}: {e}"));
    let ty = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .map(|(_, t)| t)
        .expect("the struct's type");
    match &ty.inner {
        naga::TypeInner::Struct { members, span } => (
            *span,
            members
                .iter()
                .map(|m| (m.name.clone().unwrap_or_default(), m.offset))
                .collect(),
        ),
        other => panic!("{name} is {other:?}"),
    }
}

#[test]
fn every_uniform_struct_matches_its_shader() {
    let layouts = ndvg_core::kernels::uniforms::layouts();
    for l in &layouts {
        let source = shader_source(l.shader).expect("shader source");
        let (size, members) = reflect(source, l.wgsl_struct);
        let what = format!("{}.wgsl struct {}", l.shader, l.wgsl_struct);
        assert_eq!(
            l.size as u32, size,
            "{what}: Rust writes {} bytes, WGSL reads {size}",
            l.size
        );
        let rust: Vec<(String, u32)> = l
            .fields
            .iter()
            .map(|(f, o)| (f.to_string(), *o as u32))
            .collect();
        assert_eq!(
            rust, members,
            "{what}: Rust members and offsets against WGSL's"
        );
    }
    // Every `var<uniform> X: T;` (T a struct) of every shader is generated.
    let shaders =
        std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders")).expect("shaders/");
    let mut uniforms = 0;
    for entry in shaders {
        let path = entry.expect("entry").path();
        let shader = path
            .file_stem()
            .and_then(|s| s.to_str())
            .expect("name")
            .to_string();
        let source = shader_source(&shader).expect("an embedded shader for every file");
        for line in source.lines().filter(|l| l.contains("var<uniform>")) {
            let ty = line
                .rsplit(':')
                .next()
                .unwrap()
                .trim()
                .trim_end_matches(';')
                .trim();
            if ty.starts_with("array<") {
                continue;
            }
            uniforms += 1;
            assert!(
                layouts.iter().any(|l| l.shader == shader && l.wgsl_struct == ty),
                "{shader}.wgsl: uniform of type {ty} has no generated struct in ndvg_core::kernels::uniforms"
            );
        }
    }
    assert!(
        uniforms >= layouts.len(),
        "{uniforms} uniforms, {} structs",
        layouts.len()
    );
    println!("{} uniform structs match their shaders", layouts.len());
}

/// Binding numbers live only in the shaders: kernels bind buffers by variable name
/// (`ComputeKernel::dispatch`), resolved from the composed shader with naga. Every shader's
/// group-0 variables reflect with unique numbers, a name the shader lacks is an error that
/// names the kernel and lists what it has, and a real kernel binds by name.
#[test]
fn buffers_bind_by_the_names_their_shaders_declare() {
    use ndvg_core::gpu::{compose_shader, reflect_bindings, KernelSpec};
    for shader in [
        "adam",
        "composite",
        "encoding",
        "grid_ops",
        "grid_sample",
        "losses",
        "ndvg",
        "rays",
        "scan",
        "total_variation",
    ] {
        // The scan's one host constant: values per invocation.
        let consts: &[(&str, u32)] = if shader == "scan" {
            &[("ITEMS", 16)]
        } else {
            &[]
        };
        let source = compose_shader(shader, consts, &[]).expect("compose");
        let b = reflect_bindings(shader, &source).expect("reflect");
        assert!(!b.is_empty(), "{shader}.wgsl declares no bindings");
        let mut numbers: Vec<u32> = b.iter().map(|(_, n)| *n).collect();
        numbers.sort_unstable();
        numbers.dedup();
        assert_eq!(
            numbers.len(),
            b.len(),
            "{shader}.wgsl: two variables share a binding number: {b:?}"
        );
    }
    let ctx = ndvg_tests::ctx();
    let adam = ctx
        .kernel(&KernelSpec::new("adam", "step"))
        .expect("adam kernel");
    assert_eq!(adam.binding("grad").unwrap(), 2);
    let e = adam.binding("gradient").unwrap_err().to_string();
    assert!(
        e.contains("adam.step") && e.contains("'gradient'") && e.contains("\"grad\""),
        "{e}"
    );
}

/// Row widths reach the shaders from `ndvg_core::shared::rows`: no shader indexes a shared
/// buffer with a literal width, and the ray record struct is RAY_FLOATS floats.
#[test]
fn row_widths_come_from_one_table() {
    use ndvg_core::shared::rows;
    let shared = [
        "samples",
        "comp",
        "ray_out",
        "ray_fwd",
        "sample_out",
        "sample_fwd",
        "sample_w",
        "ray_grad",
        "sample_grad",
        "comp_grad",
        "rays_rw",
        "rays",
        "ray_loss",
        "state",
    ];
    for shader in ["composite", "losses", "ndvg", "rays"] {
        let source = shader_source(shader).unwrap();
        for (i, line) in source.lines().enumerate() {
            for buf in shared {
                let at = format!("{buf}[");
                if let Some(p) = line.find(&at) {
                    let index = &line[p + at.len()..];
                    let literal_width = index.split(" * ").next().is_some_and(|w| {
                        w.ends_with('u')
                            && w[..w.len() - 1].chars().all(|c| c.is_ascii_digit())
                            && !w[..w.len() - 1].is_empty()
                    });
                    assert!(
                        !literal_width,
                        "{shader}.wgsl line {}: `{}` indexes {buf} with a literal row width",
                        i + 1,
                        line.trim()
                    );
                }
            }
        }
    }
    let (size, _) = reflect(shader_source("rays").unwrap(), "Ray");
    assert_eq!(
        size,
        4 * rows::RAY_FLOATS,
        "rays.wgsl struct Ray is {size} bytes"
    );
    let composed = ndvg_core::gpu::compose_shader("composite", &[], &[]).unwrap();
    for (name, value) in rows::ALL {
        assert!(
            composed.contains(&format!("const {name}: u32 = {value}u;")),
            "composite.wgsl does not receive {name}"
        );
    }
}
