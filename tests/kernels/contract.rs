//! The Rust<->WGSL contract: every uniform struct a kernel wrapper uploads has the size and
//! field offsets of the WGSL struct it fills (reflected with naga), and every uniform a shader
//! declares has a Rust side listed in `ndvg_core::gpu::contract`.
use ndvg_core::gpu::contract::uniform_layouts;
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
    let module = naga::front::wgsl::parse_str(&format!("{text}\n@group(0) @binding(0) var<uniform> u: {name};\n")).unwrap_or_else(|e| panic!("struct {name}: {e}"));
    let ty = module.types.iter().find(|(_, t)| t.name.as_deref() == Some(name)).map(|(_, t)| t).expect("the struct's type");
    match &ty.inner {
        naga::TypeInner::Struct { members, span } => (*span, members.iter().map(|m| (m.name.clone().unwrap_or_default(), m.offset)).collect()),
        other => panic!("{name} is {other:?}"),
    }
}

#[test]
fn every_uniform_struct_matches_its_shader() {
    let layouts = uniform_layouts();
    for l in &layouts {
        let source = shader_source(l.shader).expect("shader source");
        let (size, members) = reflect(source, l.wgsl_struct);
        let what = format!("{}.wgsl struct {}", l.shader, l.wgsl_struct);
        assert_eq!(l.size as u32, size, "{what}: Rust writes {} bytes, WGSL reads {size}", l.size);
        for (field, offset) in &l.fields {
            let m = members.iter().find(|(n, _)| n == field).unwrap_or_else(|| panic!("{what}: no member '{field}' (members: {members:?})"));
            assert_eq!(*offset as u32, m.1, "{what}: '{field}' at byte {offset} in Rust, {} in WGSL", m.1);
        }
        let named: Vec<&String> = members.iter().map(|(n, _)| n).filter(|n| !n.starts_with('_')).collect();
        assert_eq!(named.len(), l.fields.len(), "{what}: WGSL members {named:?}, Rust fields {:?}", l.fields);
    }
    // Every `var<uniform> X: T;` of every shader is covered.
    for shader in ["adam", "composite", "encoding", "grid_ops", "grid_sample", "losses", "mlp_layout", "ndvg", "rays", "scan", "total_variation"] {
        let source = shader_source(shader).unwrap();
        for line in source.lines().filter(|l| l.contains("var<uniform>")) {
            let ty = line.rsplit(':').next().unwrap().trim().trim_end_matches(';').trim();
            assert!(layouts.iter().any(|l| l.shader == shader && l.wgsl_struct == ty), "{shader}.wgsl: uniform of type {ty} has no Rust layout in ndvg_core::gpu::contract");
        }
    }
    println!("{} uniform structs match their shaders", layouts.len());
}
