//! The independent peer check of ONNX files: `tools/onnx_check.py` (onnx.checker with
//! `full_check`, the metadata, onnxruntime against the expected output) in the Python that
//! `KREISEL_PEER_PYTHON` names (`.ci/peer-venv.sh`). With `CI` set, a missing peer fails.

#![allow(dead_code)]

/// A `.npy` file (version 1.0, little-endian f32, C order).
pub fn write_npy(path: &std::path::Path, data: &[f32], shape: &[usize]) {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Magic (6) + version (2) + length (2) + header + newline, padded to 64 bytes.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend(data.iter().flat_map(|v| v.to_le_bytes()));
    std::fs::write(path, bytes).unwrap();
}

/// Runs `tools/onnx_check.py` on the model with the input and tract's output.
pub fn peer_check(model: &[u8], x: &[f32], x_shape: &[usize], y: &[f32], y_shape: &[usize]) {
    peer_check_within(model, x, x_shape, y, y_shape, 1e-4);
}

/// [`peer_check`] with onnxruntime allowed `atol` max abs from `y`.
pub fn peer_check_within(
    model: &[u8],
    x: &[f32],
    x_shape: &[usize],
    y: &[f32],
    y_shape: &[usize],
    atol: f32,
) {
    let Ok(py) = std::env::var("KREISEL_PEER_PYTHON") else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but KREISEL_PEER_PYTHON is not (.ci/peer-venv.sh makes the venv)"
        );
        eprintln!("SKIPPED the onnxruntime peer check: KREISEL_PEER_PYTHON is not set");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (m, i, o) = (
        dir.path().join("probe.onnx"),
        dir.path().join("input.npy"),
        dir.path().join("expected.npy"),
    );
    std::fs::write(&m, model).unwrap();
    write_npy(&i, x, x_shape);
    write_npy(&o, y, y_shape);
    // This file serves the trainer's tests and the workspace's end-to-end tests alike.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let tool = if root.join("tools/onnx_check.py").is_file() {
        root.join("tools/onnx_check.py")
    } else {
        root.join("../tools/onnx_check.py")
    };
    let out = std::process::Command::new(&py)
        .arg(tool)
        .args([&m, &i, &o])
        .arg(format!("--atol={atol}"))
        .output()
        .expect("run the peer check");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("onnx_check.py:\n{text}");
    assert!(out.status.success(), "peer check failed:\n{text}");
    assert!(
        text.contains("ok checker") && text.contains("ok onnxruntime"),
        "{text}"
    );
}
