use image::{GrayImage, Rgb, RgbImage};
use kreisel_hal::calibration::format::Calibration;
use kreisel_hal::capture::{stop_dir, CaptureFolder};
use kreisel_trainer::mask::*;
use std::path::Path;
use std::time::Instant;

fn cmp(a: &GrayImage, t: &GrayImage) -> RgbImage {
    let mut o = RgbImage::new(a.width(), a.height());
    for ((p, x), y) in o.pixels_mut().zip(a.pixels()).zip(t.pixels()) {
        *p = match (x[0] != 0, y[0] != 0) {
            (true, true) => Rgb([255, 255, 255]),
            (true, false) => Rgb([255, 0, 0]),
            (false, true) => Rgb([0, 128, 255]),
            _ => Rgb([0, 0, 0]),
        };
    }
    o
}

#[test]
#[ignore]
fn scratch() {
    let obj = std::env::var("OBJ").unwrap();
    let root = Path::new("/tmp/masks/caps").join(&obj);
    let folder = CaptureFolder::open(&root).unwrap();
    let cal = Calibration::load(&root.join("calibration/calibration.json")).unwrap();
    let t = Instant::now();
    let masks = mask_capture(&folder, &cal, &MaskSettings::default()).unwrap();
    println!("{:.2}s {:?}", t.elapsed().as_secs_f64(), masks.record);
    let out = Path::new("/tmp/masks/dbg").join(&obj);
    std::fs::create_dir_all(&out).unwrap();
    for s in &masks.stops {
        let gt = root.join("ground_truth").join(stop_dir(s.sequence, s.stop));
        let tr = image::open(gt.join("mask.png")).unwrap().to_luma8();
        let ts = image::open(gt.join("still_mask.png")).unwrap().to_luma8();
        println!(
            "{} {} rgbd {:.4} still {:.4}",
            s.sequence,
            s.stop,
            mask_iou(&s.rgbd, &tr),
            mask_iou(&s.still, &ts)
        );
        cmp(&s.rgbd, &tr)
            .save(out.join(format!("r_{}_{}.png", s.sequence, s.stop)))
            .unwrap();
        cmp(&s.still, &ts)
            .save(out.join(format!("s_{}_{}.png", s.sequence, s.stop)))
            .unwrap();
    }
    capture_contact_sheet(&folder, &cal, &masks.record, 0, 1, &out.join("sheet.png")).unwrap();
}

#[test]
#[ignore]
fn scratch_frame() {
    let obj = std::env::var("OBJ").unwrap();
    let seq: u32 = std::env::var("SEQ").unwrap().parse().unwrap();
    let stop: u32 = std::env::var("STOP").unwrap().parse().unwrap();
    let root = Path::new("/tmp/masks/caps").join(&obj);
    let folder = CaptureFolder::open(&root).unwrap();
    let cal = Calibration::load(&root.join("calibration/calibration.json")).unwrap();
    let (m, _) = Masker::new(
        &cal,
        load_background(&folder).unwrap(),
        folder.session.depth_scale_m,
        &MaskSettings::default(),
    )
    .unwrap();
    let f = folder.frame(seq, stop).unwrap().unwrap();
    let st = load_stop(&f).unwrap();
    let t = Instant::now();
    let a = m.analyse_rgbd(&st).unwrap();
    let t1 = t.elapsed().as_secs_f64();
    let mr0 = m.rgbd_mask(&a, 9.5);
    let s = m.analyse_still(&st, &a, &mr0).unwrap();
    let t2 = t.elapsed().as_secs_f64();
    let mr = m.rgbd_mask(&a, 9.5);
    let t3 = t.elapsed().as_secs_f64();
    let ms = m.still_mask(&s, 9.5);
    let t4 = t.elapsed().as_secs_f64();
    println!(
        "analyse_rgbd {t1:.3} still {:.3} rgbd_mask {:.3} still_mask {:.3}",
        t2 - t1,
        t3 - t2,
        t4 - t3
    );
    let out = Path::new("/tmp/masks/dbg").join(&obj);
    std::fs::create_dir_all(&out).unwrap();
    let mut d = a.difference.clone();
    for p in d.pixels_mut() {
        p[0] = (p[0] as u32 * 8).min(255) as u8;
    }
    d.save(out.join("diff.png")).unwrap();
    let mut l = a.depth.clone();
    for p in l.pixels_mut() {
        p[0] *= 120;
    }
    l.save(out.join("labels.png")).unwrap();
    let mut d = s.difference.clone();
    for p in d.pixels_mut() {
        p[0] = (p[0] as u32 * 8).min(255) as u8;
    }
    d.save(out.join("sdiff.png")).unwrap();
    let mut seeds = s.seed_object.clone();
    for (p, b) in seeds.pixels_mut().zip(s.seed_background.pixels()) {
        if b[0] != 0 {
            p[0] = 100;
        }
    }
    seeds.save(out.join("seeds.png")).unwrap();
    st.colour.save(out.join("rgb.png")).unwrap();
    st.still.save(out.join("still.png")).unwrap();
    let _ = (mr, ms);
}

#[test]
#[ignore]
fn scratch_px() {
    let root = Path::new("/tmp/masks/caps").join("paper_roll");
    let folder = CaptureFolder::open(&root).unwrap();
    let cal = Calibration::load(&root.join("calibration/calibration.json")).unwrap();
    let bg = load_background(&folder).unwrap();
    println!("bg angle {}", bg.turntable_angle_rad);
    let (m, _) = Masker::new(
        &cal,
        bg,
        folder.session.depth_scale_m,
        &MaskSettings::default(),
    )
    .unwrap();
    let f = folder.frame(1, 1).unwrap().unwrap();
    let st = load_stop(&f).unwrap();
    println!("angle {}", st.turntable_angle_rad);
    let delta = st.turntable_angle_rad - m.background.turntable_angle_rad;
    let w = warp_background(&m.background.still, &m.still_view, delta);
    for (u, v) in [(715u32, 382u32), (712, 378), (760, 390), (790, 385)] {
        let i = (v * 1200 + u) as usize;
        println!(
            "{u},{v} frame {:?} warped {:?} min {:?} max {:?} hit {:?}",
            st.still.get_pixel(u, v),
            w.value[i],
            w.min[i],
            w.max[i],
            m.still_view.platter_hit(u, v)
        );
    }
}

#[test]
#[ignore]
fn scratch_warp() {
    let root = Path::new("/tmp/masks/caps").join("paper_roll");
    let folder = CaptureFolder::open(&root).unwrap();
    let cal = Calibration::load(&root.join("calibration/calibration.json")).unwrap();
    let bg = load_background(&folder).unwrap();
    let (m, _) = Masker::new(
        &cal,
        bg,
        folder.session.depth_scale_m,
        &MaskSettings::default(),
    )
    .unwrap();
    let f = folder.frame(1, 1).unwrap().unwrap();
    let st = load_stop(&f).unwrap();
    let delta = st.turntable_angle_rad - m.background.turntable_angle_rad;
    let w = warp_background(&m.background.still, &m.still_view, delta);
    let mut img = RgbImage::new(1200, 800);
    for (i, p) in img.pixels_mut().enumerate() {
        let v = w.value[i];
        *p = Rgb([v[0] as u8, v[1] as u8, v[2] as u8]);
    }
    img.save("/tmp/masks/dbg/warped_still.png").unwrap();
    let rgb_true = image::open(root.join("ground_truth/seq_01/stop_001/still_labels.png"))
        .unwrap()
        .to_luma8();
    let mut l = rgb_true.clone();
    for p in l.pixels_mut() {
        p[0] *= 60;
    }
    l.save("/tmp/masks/dbg/still_labels.png").unwrap();
}

#[test]
#[ignore]
fn scratch_time() {
    let root = Path::new("/tmp/masks/caps").join("drill_1");
    let folder = CaptureFolder::open(&root).unwrap();
    let cal = Calibration::load(&root.join("calibration/calibration.json")).unwrap();
    let t = Instant::now();
    let (m, _) = Masker::new(
        &cal,
        load_background(&folder).unwrap(),
        folder.session.depth_scale_m,
        &MaskSettings::default(),
    )
    .unwrap();
    println!("new {:.3}", t.elapsed().as_secs_f64());
    let frames = folder.frames().unwrap();
    let mut acc = [0f64; 8];
    for f in &frames {
        let t = Instant::now();
        let st = load_stop(f).unwrap();
        acc[0] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let delta = st.turntable_angle_rad;
        let w = warp_background(&m.background.colour, &m.rgbd_view, delta);
        acc[1] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let l = depth_labels(
            &st.depth,
            &m.background.depth,
            m.depth_scale_m,
            &m.rgbd_view,
            0.004,
            0.0025,
        );
        acc[2] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let g = PlatterGain::fit(&st.colour, &w, &m.rgbd_view, &|u, v| {
            l.get_pixel(u, v)[0] == DEPTH_BACKGROUND
        });
        acc[3] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _d = colour_difference(&st.colour, &w, &m.rgbd_view, &g);
        acc[4] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let a = m.analyse_rgbd(&st).unwrap();
        acc[5] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mr = m.rgbd_mask(&a, 17.5);
        acc[6] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let s = m.analyse_still(&st, &a, &mr).unwrap();
        let _ms = m.still_mask(&s, 17.5);
        acc[7] += t.elapsed().as_secs_f64();
    }
    let n = frames.len() as f64;
    println!("per frame ms: load {:.1} warp {:.1} depth {:.1} gain {:.1} diff {:.1} analyse_rgbd {:.1} rgbd_mask {:.1} still {:.1}",
        acc[0]/n*1e3, acc[1]/n*1e3, acc[2]/n*1e3, acc[3]/n*1e3, acc[4]/n*1e3, acc[5]/n*1e3, acc[6]/n*1e3, acc[7]/n*1e3);
}

#[test]
#[ignore]
fn scratch_time_still() {
    let root = Path::new("/tmp/masks/caps").join("drill_1");
    let folder = CaptureFolder::open(&root).unwrap();
    let cal = Calibration::load(&root.join("calibration/calibration.json")).unwrap();
    let (m, _) = Masker::new(
        &cal,
        load_background(&folder).unwrap(),
        folder.session.depth_scale_m,
        &MaskSettings::default(),
    )
    .unwrap();
    let f = folder.frame(0, 1).unwrap().unwrap();
    let st = load_stop(&f).unwrap();
    let a = m.analyse_rgbd(&st).unwrap();
    let mr = m.rgbd_mask(&a, 17.5);
    for _ in 0..2 {
        let t = Instant::now();
        let s = m.analyse_still(&st, &a, &mr).unwrap();
        let t1 = t.elapsed().as_secs_f64();
        let w = warp_background(&m.background.still, &m.still_view, st.turntable_angle_rad);
        let t2 = t.elapsed().as_secs_f64();
        let g = PlatterGain::fit(&st.still, &w, &m.still_view, &|u, v| {
            s.seed_background.get_pixel(u, v)[0] != 0
        });
        let t3 = t.elapsed().as_secs_f64();
        let _d = colour_difference(&st.still, &w, &m.still_view, &g);
        let t4 = t.elapsed().as_secs_f64();
        let _ms = m.still_mask(&s, 17.5);
        let t5 = t.elapsed().as_secs_f64();
        println!(
            "analyse_still {:.1} warp {:.1} gain {:.1} diff {:.1} still_mask {:.1}",
            t1 * 1e3,
            (t2 - t1) * 1e3,
            (t3 - t2) * 1e3,
            (t4 - t3) * 1e3,
            (t5 - t4) * 1e3
        );
    }
}
