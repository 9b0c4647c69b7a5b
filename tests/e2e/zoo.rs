//! The shipped default nets (`models/zoo`): their files match their card, and they still meet
//! the card's figures on fresh rendered bin scenes. That the card's command reproduces them bit
//! for bit is tested in `tests/e2e/onboard.rs` (its quick version, run twice) and was checked at
//! full size (`BENCHMARKS.md` "Demo").

use crate::common;

use common::{json, run_ok};
use kreisel::zoo::{load_zoo, shipped_zoo};

/// What the card's figures may lose on other scenes: the card scores 20 bin scenes, this test
/// 8 others, and per-scene mIoU varies (measured: see `BENCHMARKS.md`).
const MIOU_SLACK: f64 = 0.08;

#[test]
fn the_shipped_zoo_matches_its_card_and_fits_in_git() {
    let zoo = load_zoo(&shipped_zoo()).expect("models/zoo matches its card");
    let total: u64 = zoo.card.files.iter().map(|f| f.bytes).sum();
    assert!(total <= 20 << 20, "{total} bytes");
    assert!(!zoo.card.quick);
    assert!(zoo
        .card
        .command
        .starts_with("kreisel zoo make --out models/zoo"));
    let checked = run_ok(&["zoo", "check"]);
    assert!(checked.contains("every file matches its card"), "{checked}");
    let md = std::fs::read_to_string(shipped_zoo().join("CARD.md")).unwrap();
    for f in &zoo.card.files {
        assert!(md.contains(&f.sha256), "CARD.md lacks {}", f.name);
    }
    // A changed file is refused, naming it.
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(shipped_zoo()).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, tmp.path().join(p.file_name().unwrap())).unwrap();
    }
    let mut onnx = std::fs::read(tmp.path().join("pose.onnx")).unwrap();
    let n = onnx.len();
    onnx[n - 1] ^= 1;
    std::fs::write(tmp.path().join("pose.onnx"), onnx).unwrap();
    let e = format!("{:#}", load_zoo(tmp.path()).unwrap_err());
    assert!(e.contains("pose.onnx") && e.contains("sha256"), "{e}");
}

#[test]
fn the_shipped_nets_still_meet_their_card_on_fresh_bin_scenes() {
    let zoo = load_zoo(&shipped_zoo()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("eval");
    run_ok(&[
        "eval",
        "--models",
        shipped_zoo().to_str().unwrap(),
        "--objects",
        &zoo.card.known.join(","),
        "--bins",
        "8",
        "--seed",
        "4242",
        "--out",
        out.to_str().unwrap(),
    ]);
    let e = json(&out.join("eval.json"));
    let miou = e["miou"].as_f64().unwrap();
    assert!(
        miou >= zoo.card.eval.miou - MIOU_SLACK,
        "mIoU {miou} on fresh scenes, the card says {}",
        zoo.card.eval.miou
    );
    // Symmetric objects are posed as well as the card says (ICP; ADD-S recall).
    let card_recall = zoo.card.eval.overall.add_s_recall_icp.unwrap_or(0.0);
    let recall = e["overall"]["add_s_recall_icp"].as_f64().unwrap_or(0.0);
    assert!(
        recall >= card_recall - 0.2,
        "ADD(-S) recall {recall}, the card says {card_recall}"
    );
}

/// `kreisel eval` of the shipped nets on `bins` fresh scenes of their objects without ICP, with
/// `extra` flags, into `out`: its `eval.json`.
fn eval_without_icp(
    out: &std::path::Path,
    bins: usize,
    seed: u64,
    extra: &[&str],
) -> serde_json::Value {
    let zoo = load_zoo(&shipped_zoo()).unwrap();
    let (objects, models) = (zoo.card.known.join(","), shipped_zoo());
    let (bins, seed) = (bins.to_string(), seed.to_string());
    let mut args = vec![
        "eval",
        "--models",
        models.to_str().unwrap(),
        "--objects",
        &objects,
        "--bins",
        &bins,
        "--seed",
        &seed,
        "--no-icp",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_ok(&args);
    json(&out.join("eval.json"))
}

/// Instances found (mask IoU ≥ 0.5 with a true one) and false detections, over all classes.
fn found_and_false(eval: &serde_json::Value) -> (f64, f64) {
    let mut sums = (0.0, 0.0);
    for (class, c) in eval["per_class"].as_object().unwrap() {
        if class == "background" {
            continue;
        }
        let recall = c["instance_recall"].as_f64().unwrap_or(0.0);
        sums.0 += recall * c["instances"].as_f64().unwrap();
        sums.1 += c["false_detections"].as_f64().unwrap();
    }
    sums
}

/// The runtime parts one class's heap at its depth edges: on the same bin scenes, with the
/// shipped nets, the depth cut finds far more whole instances than the label map's components.
#[test]
fn depth_edges_part_heaped_instances_of_one_class() {
    let tmp = tempfile::tempdir().unwrap();
    let eval = |name: &str, extra: &[&str]| {
        found_and_false(&eval_without_icp(&tmp.path().join(name), 6, 4242, extra))
    };
    let (plain, plain_false) = eval("plain", &["--no-depth-cut"]);
    let (cut, cut_false) = eval("cut", &[]);
    // Measured: 21 → 43 found, false detections 1.5–2.6× (BENCHMARKS.md, "Runtime").
    assert!(
        cut >= 1.4 * plain,
        "found {cut} with the cut, {plain} without (false {cut_false}, {plain_false})"
    );
    let (looser, _) = eval("looser", &["--depth-jump-mm", "1000"]);
    assert!(
        (looser - plain).abs() < 0.5,
        "a 1-m jump cuts nothing: {looser} against {plain}"
    );
}

/// The runtime snaps the net's label edges to the depth edges (`runtime/src/snap.rs`): on
/// fresh bin scenes, with the shipped nets and no ICP (so nothing else changes the labels), the
/// snapped labels score higher than the net's own, the share of the objects' unions lost to
/// false positives at their edges falls, and with the band at 0 the labels are the net's. The
/// snap is measured on the bilinear labels it parts the instances on (`--bilinear-labels`):
/// the colour-guided ones swell less, and without ICP the snap repeated on them costs their
/// mIoU 0.005 on these scenes (BENCHMARKS.md, "Runtime").
#[test]
fn depth_edges_mend_the_nets_swollen_masks() {
    let tmp = tempfile::tempdir().unwrap();
    let eval = |name: &str, extra: &[&str]| {
        let mut args = vec!["--bilinear-labels"];
        args.extend_from_slice(extra);
        eval_without_icp(&tmp.path().join(name), 20, 777, &args)
    };
    let edge_fp = |e: &serde_json::Value, key: &str| -> f64 {
        let losses = e[key].as_object().unwrap();
        let objects: Vec<_> = losses.iter().filter(|(c, _)| *c != "background").collect();
        for (class, l) in &objects {
            let sum: f64 = ["iou", "fp_near", "fp_far", "fn_near", "fn_far"]
                .iter()
                .map(|k| l[*k].as_f64().unwrap())
                .sum();
            assert!((sum - 1.0).abs() < 1e-9, "{class}: the shares sum to {sum}");
        }
        objects
            .iter()
            .map(|(_, l)| l["fp_near"].as_f64().unwrap())
            .sum::<f64>()
            / objects.len() as f64
    };
    let snapped = eval("snapped", &[]);
    let (miou, net) = (
        snapped["miou"].as_f64().unwrap(),
        snapped["miou_net"].as_f64().unwrap(),
    );
    // Measured (BENCHMARKS.md, "Runtime"): session 20's nets 0.779 → 0.81 on the card's
    // scenes; the zoo of session 32, whose masks swell less, 0.886 → 0.900 there and 0.882 →
    // 0.891 on these 20 (on 4 of them the snap lost 0.001: too few to judge the snap by).
    assert!(miou >= net + 0.005, "mIoU {miou} snapped, {net} the net's");
    let (after, before) = (
        edge_fp(&snapped, "iou_losses"),
        edge_fp(&snapped, "iou_losses_net"),
    );
    assert!(
        after < before,
        "false positives at the edges: {after} snapped, {before} before"
    );
    let off = eval("off", &["--edge-band-px", "0"]);
    assert_eq!(off["miou"], off["miou_net"]);
    assert_eq!(
        off["miou_net"], snapped["miou_net"],
        "the net's own labels are the same"
    );
}
