//! Pretrained backbones: a safetensors file in torchvision's ResNet-18 layout (written by
//! `tools/torchvision_resnet.py` in the peer venv; its layout was checked against torchvision's
//! own `resnet18().state_dict()` with `--check`) loads into the ResNet-18 configuration of the
//! backbone — BatchNorm `weight` / `bias` as gamma / beta, `downsample.0` / `.1` as the
//! projection's conv and norm, the classifier `fc` ignored — and a backbone of another shape
//! is refused naming the file.

use burn::tensor::Device;
use kreisel_trainer::nets::backbone::{Backbone, BackboneConfig};
use kreisel_trainer::nets::layers::values;
use safetensors::SafeTensors;

fn file_values(st: &SafeTensors, name: &str) -> Vec<f32> {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn torchvision_resnet18_weights_load_into_the_backbone() {
    let py = match std::env::var("KREISEL_PEER_PYTHON") {
        Ok(p) => p,
        Err(_) => panic!(
            "KREISEL_PEER_PYTHON is not set: `export KREISEL_PEER_PYTHON=\"$(bash .ci/peer-venv.sh)\"` \
             (the test writes its torchvision-layout file with numpy + safetensors there)"
        ),
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    let tool =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/torchvision_resnet.py");
    let out = std::process::Command::new(&py)
        .arg(&tool)
        .arg(&path)
        .output()
        .expect("run the tool");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let device = Device::flex();
    let mut net = Backbone::new(&BackboneConfig::resnet18(), &device);
    net.load_torchvision(&path)
        .expect("torchvision weights load");
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let pairs = [
        ("conv1.weight", values(net.conv1.weight.val(), "w").unwrap()),
        ("bn1.weight", values(net.bn1.gamma.val(), "g").unwrap()),
        ("bn1.bias", values(net.bn1.beta.val(), "b").unwrap()),
        (
            "bn1.running_var",
            values(net.bn1.running_var.value(), "v").unwrap(),
        ),
        (
            "layer1.1.conv2.weight",
            values(net.layer1[1].conv2.weight.val(), "w").unwrap(),
        ),
        (
            "layer3.0.downsample.0.weight",
            values(
                net.layer3[0].downsample.as_ref().unwrap().conv.weight.val(),
                "w",
            )
            .unwrap(),
        ),
        (
            "layer4.0.downsample.1.running_mean",
            values(
                net.layer4[0]
                    .downsample
                    .as_ref()
                    .unwrap()
                    .bn
                    .running_mean
                    .value(),
                "m",
            )
            .unwrap(),
        ),
    ];
    for (name, ours) in pairs {
        assert_eq!(ours, file_values(&st, name), "{name}");
    }

    // The light backbone has other shapes: refused, naming the file.
    let mut light = Backbone::new(&BackboneConfig::light(), &device);
    let e = light.load_torchvision(&path).unwrap_err().to_string();
    assert!(e.contains("resnet18.safetensors"), "{e}");
    // Another extension is refused too.
    let e = light
        .load_torchvision(&dir.path().join("w.bin"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("w.bin"), "{e}");
}
