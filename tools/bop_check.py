#!/usr/bin/env python3
"""Peer check of Kreisel's BOP export (DIR/pose), written independently of the Rust writer.

Reads the dataset the way BOP's loaders do (bop_toolkit_lib.inout conventions: JSON keys are
decimal strings of ints, cam_R_m2c is 3x3 row-major, cam_t_m2c a 3x1 vector in mm, cam_K 3x3
row-major with pixel centres at integer coordinates), parses the ASCII PLY models itself and
checks, for every scene of every split:

  (a) the model points projected with K [R | t] into each image: of those that fall inside the
      image, at least 95 % land on a nonzero pixel of mask/ dilated by one pixel (a 3x3
      neighbourhood: the tolerance for rounding at the silhouette); at least one point must
      fall inside when the mask is not empty; (a') the box of those projected pixels matches
      the mask's box, each side within max(2 px, 10 % of the box's width / height) (catches a
      wrong scale or distance, which shrinks the projection into the middle of the mask);
  (b) bbox_obj, bbox_visib, px_count_all, px_count_valid, px_count_visib in scene_gt_info.json
      equal what mask/ and mask_visib/ show (BOP's box convention: [x, y, x_max - x_min,
      y_max - y_min], [-1, -1, -1, -1] when empty; no depth is exported, so px_count_valid
      must equal px_count_all), and mask_visib lies inside mask;
  (c) visib_fract = px_count_visib / px_count_all of the file (0 when px_count_all is 0);
  (d) rgb and mask sizes agree, the image ids of the three JSON files are the same and run
      0..n-1, every obj_id has a model; models_info's extents match the PLY, its diameter is
      exact (clouds up to 8000 points) or within bounds, symmetries are rigid transforms.

Prints one summary line per scene; on failure prints every problem as `FILE: image ID: what`
to stderr and exits 1. Needs Python 3, numpy and Pillow only.

Usage: python3 tools/bop_check.py DIR/pose [--min-inside 0.95] [--dilate-px 1]
           [--box-tol-px 2] [--box-tol-fraction 0.1]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

EXACT_DIAMETER_MAX_POINTS = 8000


class Problems:
    def __init__(self):
        self.items = []

    def add(self, path, image_id, what):
        where = f"{path}: image {image_id}: " if image_id is not None else f"{path}: "
        self.items.append(where + what)


def load_id_keyed(path, problems):
    """A BOP JSON keyed by ids: {int(key): value}; None when unreadable."""
    try:
        with open(path, "r", encoding="utf-8") as f:
            raw = json.load(f)
    except (OSError, ValueError) as e:
        problems.add(path, None, f"cannot read: {e}")
        return None
    if not isinstance(raw, dict):
        problems.add(path, None, "not a JSON object keyed by ids")
        return None
    out = {}
    for k, v in raw.items():
        try:
            out[int(k)] = v
        except ValueError:
            problems.add(path, None, f"key {k!r} is not an integer id")
    return out


def read_ascii_ply(path):
    """Vertices of an ASCII PLY as a dict of property name -> 1-D float array."""
    with open(path, "r", encoding="ascii") as f:
        if f.readline().strip() != "ply":
            raise ValueError("not a PLY file")
        fmt = f.readline().split()
        if fmt[:2] != ["format", "ascii"]:
            raise ValueError(f"format {' '.join(fmt[1:])}: only ASCII PLY is expected")
        elements = []  # (name, count, [property names])
        while True:
            line = f.readline()
            if not line:
                raise ValueError("no end_header")
            words = line.split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    elements[-1][2].append(("list", words[4]))
                else:
                    elements[-1][2].append(("scalar", words[2]))
        vertex = None
        for name, count, props in elements:
            rows = [f.readline().split() for _ in range(count)]
            if name != "vertex":
                continue
            if any(kind == "list" for kind, _ in props):
                raise ValueError("list property in vertex element")
            if any(len(r) != len(props) for r in rows):
                raise ValueError("a vertex line has the wrong number of values")
            data = np.array(rows, dtype=np.float64).reshape(count, len(props))
            vertex = {p: data[:, i] for i, (_, p) in enumerate(props)}
        if vertex is None:
            raise ValueError("no vertex element")
        return vertex


def exact_diameter(pts):
    best = 0.0
    for i in range(0, len(pts), 512):
        block = pts[i : i + 512]
        d2 = ((block[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
        best = max(best, float(d2.max()))
    return best ** 0.5


def check_models(root, problems):
    """Loads and checks models_info.json and the PLYs; returns {obj_id: Nx3 points in mm}."""
    info_path = root / "models" / "models_info.json"
    info = load_id_keyed(info_path, problems)
    models = {}
    if info is None:
        return models
    for obj_id, m in sorted(info.items()):
        ply_path = root / "models" / f"obj_{obj_id:06d}.ply"
        try:
            v = read_ascii_ply(ply_path)
            pts = np.stack([v["x"], v["y"], v["z"]], axis=1)
        except (OSError, ValueError, KeyError) as e:
            problems.add(ply_path, None, f"cannot read the model: {e}")
            continue
        if len(pts) == 0:
            problems.add(ply_path, None, "no vertices")
            continue
        models[obj_id] = pts
        for key in ("nx", "ny", "nz"):
            if key not in v:
                problems.add(ply_path, None, f"no {key} property (BOP models have normals)")
        where = f"{info_path} [obj {obj_id}]"
        try:
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            for a, axis in enumerate("xyz"):
                if abs(m[f"min_{axis}"] - lo[a]) > 1e-3:
                    problems.add(where, None, f"min_{axis} {m[f'min_{axis}']} but the PLY has {lo[a]}")
                if abs(m[f"size_{axis}"] - (hi[a] - lo[a])) > 1e-3:
                    problems.add(where, None, f"size_{axis} {m[f'size_{axis}']} but the PLY spans {hi[a] - lo[a]}")
            diam = float(m["diameter"])
            if len(pts) <= EXACT_DIAMETER_MAX_POINTS:
                d = exact_diameter(pts)
                if abs(diam - d) > 1e-3:
                    problems.add(where, None, f"diameter {diam} but the points' is {d}")
            else:
                rng = np.random.default_rng(0)
                sub = pts[rng.choice(len(pts), EXACT_DIAMETER_MAX_POINTS, replace=False)]
                lower = exact_diameter(sub)
                upper = float(np.linalg.norm(hi - lo))
                if not (lower - 1e-3 <= diam <= upper + 1e-3):
                    problems.add(where, None, f"diameter {diam} outside [{lower}, {upper}]")
            for s in m.get("symmetries_discrete", []):
                t = np.array(s, dtype=np.float64).reshape(4, 4)
                r = t[:3, :3]
                if (
                    np.abs(r @ r.T - np.eye(3)).max() > 1e-6
                    or abs(np.linalg.det(r) - 1) > 1e-6
                    or np.abs(t[3] - [0, 0, 0, 1]).max() > 1e-9
                ):
                    problems.add(where, None, "a discrete symmetry is not a rigid transform")
            axes = []
            for s in m.get("symmetries_continuous", []):
                if abs(np.linalg.norm(s["axis"]) - 1) > 1e-6 or len(s["offset"]) != 3:
                    problems.add(where, None, "a continuous symmetry axis is not a unit vector")
                axes.append(np.array(s["axis"], dtype=np.float64))
            # Together (BOP combines every discrete symmetry with every continuous rotation),
            # a discrete symmetry must map each continuous axis onto itself or its reverse.
            for s in m.get("symmetries_discrete", []):
                r = np.array(s, dtype=np.float64).reshape(4, 4)[:3, :3]
                for a in axes:
                    if abs(abs(float(np.dot(r @ a, a))) - 1) > 1e-6:
                        problems.add(where, None, "a discrete symmetry moves the continuous symmetry axis")
        except (KeyError, TypeError, ValueError) as e:
            problems.add(where, None, f"malformed entry: {e!r}")
    return models


def bop_bbox(mask):
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def dilate(mask, px):
    out = mask.copy()
    h, w = mask.shape
    for dy in range(-px, px + 1):
        for dx in range(-px, px + 1):
            shifted = np.zeros_like(mask)
            ys = slice(max(dy, 0), h + min(dy, 0))
            yd = slice(max(-dy, 0), h + min(-dy, 0))
            xs = slice(max(dx, 0), w + min(dx, 0))
            xd = slice(max(-dx, 0), w + min(-dx, 0))
            shifted[ys, xs] = mask[yd, xd]
            out |= shifted
    return out


def load_gray(path, problems, im_id):
    try:
        with Image.open(path) as im:
            if im.mode not in ("L", "1", "I;16", "I"):
                problems.add(path, im_id, f"mask mode {im.mode}, expected 8-bit grey")
            return np.array(im) != 0
    except OSError as e:
        problems.add(path, im_id, f"cannot read: {e}")
        return None


def check_scene(scene, models, args, problems):
    n_before = len(problems.items)
    paths = {n: scene / f"scene_{n}.json" for n in ("gt", "camera", "gt_info")}
    files = {n: load_id_keyed(p, problems) for n, p in paths.items()}
    if any(v is None for v in files.values()):
        return None
    gt, cam, info = files["gt"], files["camera"], files["gt_info"]
    ids = sorted(gt)
    if ids != list(range(len(ids))):
        missing = sorted(set(range(max(ids, default=-1) + 1)) - set(ids))
        problems.add(paths["gt"], missing[0] if missing else None, "image ids are not 0..n-1 without gaps")
    for n in ("camera", "gt_info"):
        if sorted(files[n]) != ids:
            diff = sorted(set(files[n]) ^ set(ids))
            problems.add(paths[n], diff[0], "image ids differ from scene_gt.json's")
    samples_path = scene / "samples.json"
    try:
        samples = json.loads(samples_path.read_text(encoding="utf-8"))
        if [s.get("image_id") for s in samples] != list(range(len(ids))):
            problems.add(samples_path, None, "samples are not the scene's images ordered by image_id")
    except (OSError, ValueError, AttributeError) as e:
        problems.add(samples_path, None, f"cannot read: {e}")
    worst_inside = 1.0
    for im_id in ids:
        if im_id not in cam or im_id not in info:
            continue
        try:
            K = np.array(cam[im_id]["cam_K"], dtype=np.float64).reshape(3, 3)
        except (KeyError, TypeError, ValueError) as e:
            problems.add(paths["camera"], im_id, f"bad cam_K: {e!r}")
            continue
        rgb_path = scene / "rgb" / f"{im_id:06d}.png"
        try:
            with Image.open(rgb_path) as im:
                width, height = im.size
                if im.mode != "RGB":
                    problems.add(rgb_path, im_id, f"mode {im.mode}, expected RGB")
        except OSError as e:
            problems.add(rgb_path, im_id, f"cannot read: {e}")
            continue
        if not isinstance(gt[im_id], list) or not isinstance(info[im_id], list):
            problems.add(paths["gt"], im_id, "scene_gt / scene_gt_info entries must be lists of instances")
            continue
        if len(info[im_id]) != len(gt[im_id]):
            problems.add(paths["gt_info"], im_id, f"{len(info[im_id])} entries, scene_gt.json has {len(gt[im_id])}")
            continue
        for gt_id, (g, gi) in enumerate(zip(gt[im_id], info[im_id])):
            if not isinstance(gi, dict):
                problems.add(paths["gt_info"], im_id, f"gt {gt_id}: not a JSON object")
                continue
            try:
                R = np.array(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                t = np.array(g["cam_t_m2c"], dtype=np.float64).reshape(3, 1)
                obj_id = int(g["obj_id"])
            except (KeyError, TypeError, ValueError) as e:
                problems.add(paths["gt"], im_id, f"gt {gt_id}: malformed: {e!r}")
                continue
            if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
                problems.add(paths["gt"], im_id, f"gt {gt_id}: cam_R_m2c is not a rotation")
            masks = {}
            for kind in ("mask", "mask_visib"):
                p = scene / kind / f"{im_id:06d}_{gt_id:06d}.png"
                m = load_gray(p, problems, im_id)
                if m is not None and m.shape != (height, width):
                    problems.add(p, im_id, f"{m.shape[1]}x{m.shape[0]} pixels, rgb is {width}x{height}")
                    m = None
                masks[kind] = m
            mask, visib = masks["mask"], masks["mask_visib"]
            if mask is None or visib is None:
                continue
            # (b), (c): the gt info against the masks.
            n_all, n_visib = int(mask.sum()), int(visib.sum())
            expect = {
                "bbox_obj": bop_bbox(mask),
                "bbox_visib": bop_bbox(visib),
                "px_count_all": n_all,
                "px_count_valid": n_all,
                "px_count_visib": n_visib,
            }
            for key, want in expect.items():
                if gi.get(key) != want:
                    problems.add(paths["gt_info"], im_id, f"gt {gt_id}: {key} {gi.get(key)} but the masks give {want}")
            # visib_fract against the file's own counts (which (b) checked against the masks).
            f_all, f_visib = gi.get("px_count_all"), gi.get("px_count_visib")
            if isinstance(f_all, int) and isinstance(f_visib, int):
                fract = f_visib / f_all if f_all > 0 else 0.0
                got = gi.get("visib_fract")
                if not isinstance(got, (int, float)) or abs(got - fract) > 1e-9:
                    problems.add(paths["gt_info"], im_id, f"gt {gt_id}: visib_fract {got} but px_count_visib / px_count_all = {fract}")
            if (visib & ~mask).any():
                problems.add(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", im_id, "visible pixels outside mask/")
            # (a): the model projected with the pose lands on the mask.
            if obj_id not in models:
                problems.add(paths["gt"], im_id, f"gt {gt_id}: obj_id {obj_id} has no model")
                continue
            pc = R @ models[obj_id].T + t
            front = pc[2] > 1e-6
            proj = K @ pc[:, front]
            u = proj[0] / proj[2]
            v = proj[1] / proj[2]
            col = np.floor(u + 0.5).astype(np.int64)
            row = np.floor(v + 0.5).astype(np.int64)
            inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
            n_inside = int(inside.sum())
            if n_inside == 0:
                if n_all > 0:
                    problems.add(paths["gt"], im_id, f"gt {gt_id}: no model point projects into the image, but the mask has {n_all} pixels")
                continue
            hit = dilate(mask, args.dilate_px)[row[inside], col[inside]]
            frac = float(hit.mean())
            worst_inside = min(worst_inside, frac)
            if frac < args.min_inside:
                problems.add(paths["gt"], im_id, f"gt {gt_id}: only {100 * frac:.1f} % of the {n_inside} model points projected into the image land on mask/ (dilated {args.dilate_px} px; need {100 * args.min_inside:.0f} %)")
            # (a'): and they span the mask's box (catches a wrong scale or distance, which
            # shrinks the projection into the middle of the mask).
            ys, xs = np.nonzero(mask)
            if len(xs):
                want = np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=np.float64)
                got = np.array([col[inside].min(), row[inside].min(), col[inside].max(), row[inside].max()], dtype=np.float64)
                tol_x = max(args.box_tol_px, args.box_tol_fraction * (want[2] - want[0] + 1))
                tol_y = max(args.box_tol_px, args.box_tol_fraction * (want[3] - want[1] + 1))
                err = np.abs(got - want)
                if err[0] > tol_x or err[2] > tol_x or err[1] > tol_y or err[3] > tol_y:
                    problems.add(paths["gt"], im_id, f"gt {gt_id}: the projected model spans x {got[0]:.0f}..{got[2]:.0f}, y {got[1]:.0f}..{got[3]:.0f} but mask/ spans x {want[0]:.0f}..{want[2]:.0f}, y {want[1]:.0f}..{want[3]:.0f} (tolerance {tol_x:.1f} x {tol_y:.1f} px)")
    ok = len(problems.items) == n_before
    return len(ids), worst_inside, ok


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="the BOP dataset root (DIR/pose)")
    ap.add_argument("--min-inside", type=float, default=0.95)
    ap.add_argument("--dilate-px", type=int, default=1)
    ap.add_argument("--box-tol-px", type=float, default=2.0)
    ap.add_argument("--box-tol-fraction", type=float, default=0.1)
    args = ap.parse_args()
    root = args.root
    problems = Problems()
    cam_path = root / "camera.json"
    try:
        cam = json.loads(cam_path.read_text(encoding="utf-8"))
        for key in ("cx", "cy", "fx", "fy", "width", "height", "depth_scale"):
            if not isinstance(cam.get(key), (int, float)):
                problems.add(cam_path, None, f"no number {key}")
    except (OSError, ValueError, AttributeError) as e:
        problems.add(cam_path, None, f"cannot read: {e}")
    models = check_models(root, problems)
    scenes = 0
    images = 0
    splits = sorted(p for p in root.iterdir() if p.is_dir() and p.name != "models") if root.is_dir() else []
    for split in splits:
        for scene in sorted(p for p in split.iterdir() if p.is_dir()):
            if not (len(scene.name) == 6 and scene.name.isdigit()):
                problems.add(scene, None, "scene folder name is not a 6-digit id")
                continue
            result = check_scene(scene, models, args, problems)
            scenes += 1
            if result is None:
                print(f"{split.name}/{scene.name}: unreadable")
                continue
            n, worst, ok = result
            images += n
            status = "ok" if ok else "FAILED"
            print(f"{split.name}/{scene.name}: {n} images, worst on-mask fraction {worst:.4f}, {status}")
    if scenes == 0:
        problems.add(root, None, "no scenes (DIR/pose/<split>/<scene id>/)")
    print(f"{len(models)} models, {scenes} scenes, {images} images, {len(problems.items)} problems")
    if problems.items:
        for p in problems.items:
            print(p, file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
