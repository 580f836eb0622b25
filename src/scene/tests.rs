use super::*;
use std::f64::consts::FRAC_1_PI;

const W: usize = 40;
const H: usize = 30;

fn dir(elevation_deg: f64, azimuth_deg: f64) -> [f64; 3] {
    let (e, a) = (elevation_deg.to_radians(), azimuth_deg.to_radians());
    [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()]
}

fn px(img: &RgbImage, i: usize, j: usize) -> [f32; 3] {
    let k = (j * img.width + i) * 3;
    [img.pixels[k], img.pixels[k + 1], img.pixels[k + 2]]
}

fn lum(c: [f32; 3]) -> f32 {
    c[0] + c[1] + c[2]
}

#[test]
fn scene_names_round_trip() {
    for k in SceneKind::ALL {
        assert_eq!(SceneKind::from_name(k.name()), Some(k));
    }
    assert_eq!(SceneKind::from_name("Relief"), Some(SceneKind::Relief));
    assert_eq!(SceneKind::from_name("cornell"), None);
}

#[test]
fn bad_sizes_are_rejected() {
    for (w, h) in [(0, 10), (10, 0), (MAX_SIDE + 1, 10), (10, MAX_SIDE + 1)] {
        match Renderer::new(SceneKind::Relief, w, h) {
            Err(Error::Invalid(_)) => {}
            other => panic!("{w}x{h}: expected Error::Invalid, got {other:?}"),
        }
    }
    let r = Renderer::new(SceneKind::Spheres, 3, 2).unwrap();
    assert_eq!((r.width(), r.height()), (3, 2));
    let img = r.render([0.0, 0.0, 1.0]);
    assert_eq!((img.width, img.height, img.pixels.len()), (3, 2, 18));
}

#[test]
fn render_is_linear() {
    for kind in SceneKind::ALL {
        let r = Renderer::new(kind, W, H).unwrap();
        let (a, b) = (dir(35.0, 20.0), dir(60.0, 200.0));
        let (wa, wb) = ([0.7f32, 1.3, 0.2], [2.0f32, 0.5, 1.0]);
        let (ia, ib) = (r.render(a), r.render(b));
        // A below-horizon light in the set must add nothing.
        let mix = r.render_weighted(&[(a, wa), ([0.0, 1.0, -0.2], [5.0; 3]), (b, wb)]);
        let mut max = 0.0f32;
        for k in 0..mix.pixels.len() {
            let c = k % 3;
            let want = wa[c] * ia.pixels[k] + wb[c] * ib.pixels[k];
            max = max.max(want.abs());
            let err = (mix.pixels[k] - want).abs();
            assert!(
                err <= 1e-5 * want.abs() + 1e-9,
                "{kind:?} value {k}: {} vs {want}",
                mix.pixels[k]
            );
        }
        assert!(max > 0.0, "{kind:?}: image is black");
        assert!(r.render_weighted(&[]).pixels.iter().all(|&v| v == 0.0));
    }
}

#[test]
fn below_horizon_is_black_and_values_are_sane() {
    for kind in SceneKind::ALL {
        let r = Renderer::new(kind, W, H).unwrap();
        for l in [
            [0.0, 0.0, -1.0],
            [1.0, 0.0, 0.0],
            [0.3, -0.9, -0.1],
            [0.0; 3],
        ] {
            assert!(
                r.render(l).pixels.iter().all(|&v| v == 0.0),
                "{kind:?} {l:?}"
            );
        }
        for l in [dir(90.0, 0.0), dir(3.0, 45.0), dir(40.0, 250.0)] {
            let img = r.render(l);
            assert!(
                img.pixels.iter().all(|v| v.is_finite() && *v >= 0.0),
                "{kind:?} {l:?}"
            );
            assert!(img.pixels.iter().any(|&v| v > 0.0), "{kind:?} {l:?}");
        }
    }
}

#[test]
fn renders_are_deterministic() {
    for kind in SceneKind::ALL {
        let r1 = Renderer::new(kind, W, H).unwrap();
        let r2 = Renderer::new(kind, W, H).unwrap();
        let l = dir(25.0, 130.0);
        let a = r1.render(l);
        let b = r1.render(l);
        let c = r2.render(l);
        assert!(
            a.pixels
                .iter()
                .zip(&b.pixels)
                .all(|(x, y)| x.to_bits() == y.to_bits())
        );
        assert!(
            a.pixels
                .iter()
                .zip(&c.pixels)
                .all(|(x, y)| x.to_bits() == y.to_bits())
        );
    }
}

#[test]
fn lambertian_units() {
    // The relief's cloth far from the coin, lit from straight above.
    let r = Renderer::new(SceneKind::Relief, W, H).unwrap();
    let img = r.render([0.0, 0.0, 1.0]);
    let c = px(&img, 0, 0);
    for k in 0..3 {
        let want = (relief::CLOTH_ALBEDO[k] * FRAC_1_PI) as f32;
        assert!((c[k] - want).abs() < 1e-6, "{c:?}");
    }
    // At 60° elevation it is cos(30°) of that.
    let img = r.render(dir(60.0, 10.0));
    let c2 = px(&img, 0, 0);
    assert!((c2[1] / c[1] - 0.75f32.sqrt()).abs() < 1e-5);
}

#[test]
fn relief_grazing_light_casts_shadows() {
    let r = Renderer::new(SceneKind::Relief, W, H).unwrap();
    let top = r.render([0.0, 0.0, 1.0]);
    // The coin's centre is lit from above.
    assert!(lum(px(&top, W / 2, H / 2)) > 0.05);
    let graze = r.render(dir(10.0, 0.0));
    // Cloth just left of the coin lies in the coin's shadow (light from +x);
    // cloth further left is lit.
    let (near, far) = (px(&graze, 6, 14), px(&graze, 1, 14));
    assert_eq!(lum(near), 0.0, "{near:?}");
    assert!(lum(far) > 0.02, "{far:?}");
    assert!(lum(px(&top, 6, 14)) > 0.2);
    // On the whole image, some pixels lit from above are in full shadow.
    let shadowed = (0..W * H)
        .filter(|&p| {
            let (i, j) = (p % W, p / W);
            lum(px(&top, i, j)) > 0.05 && lum(px(&graze, i, j)) == 0.0
        })
        .count();
    assert!(shadowed >= 10, "{shadowed} shadowed pixels");
}

#[test]
fn spheres_cast_shadows_under_overhead_light() {
    let (w, h) = (80, 60);
    let r = Renderer::new(SceneKind::Spheres, w, h).unwrap();
    let SceneData::Spheres(scene) = &r.scene else {
        unreachable!()
    };
    let spheres = scene.sphere_list();
    let img = r.render([0.0, 0.0, 1.0]);
    let (mut under, mut far) = (Vec::new(), Vec::new());
    for p in 0..w * h {
        let verts = &r.vertices[r.starts[p]..r.starts[p + 1]];
        if verts.len() != 4 || verts.iter().any(|v| v.normal != [0.0, 0.0, 1.0]) {
            continue; // not purely ground
        }
        // Horizontal distance of each vertex to the nearest sphere axis, in radii.
        let d = |v: &Vertex| {
            spheres
                .iter()
                .map(|(c, rad)| {
                    let (dx, dy) = (v.pos[0] as f64 - c.x, v.pos[1] as f64 - c.y);
                    (dx * dx + dy * dy).sqrt() / rad
                })
                .fold(f64::INFINITY, f64::min)
        };
        let l = lum(px(&img, p % w, p / w));
        if verts.iter().all(|v| d(v) < 0.8) {
            under.push(l);
        } else if verts.iter().all(|v| d(v) > 3.0 && (v.pos[1] as f64) < -2.5) {
            far.push(l);
        }
    }
    assert!(
        under.len() >= 4,
        "{} ground pixels under spheres",
        under.len()
    );
    assert!(far.len() >= 20, "{} far ground pixels", far.len());
    assert!(under.iter().all(|&l| l == 0.0), "{under:?}");
    let dark = 3.0 * 0.18 * FRAC_1_PI as f32;
    assert!(far.iter().all(|&l| l >= 0.9 * dark), "{far:?}");
}

#[test]
fn spheres_scene_is_in_frame() {
    // Every sphere's centre projects inside the 4:3 frame, away from the edge.
    let scene = spheres::SpheresScene::new(320, 240);
    for (c, rad) in scene.sphere_list() {
        let (x, y) = scene.project(c).unwrap();
        assert!(
            x > 20.0 && x < 300.0 && y > 20.0 && y < 220.0,
            "{c:?} r {rad} at {x},{y}"
        );
    }
}

/// The tabletop renderer at `w`×`h` and its scene.
fn tabletop(w: usize, h: usize) -> Renderer {
    Renderer::new(SceneKind::Tabletop, w, h).unwrap()
}

/// Whether pixel `p` of `r` shows only the table (every sub-sample on z = 0).
fn on_table(r: &Renderer, p: usize) -> bool {
    let verts = &r.vertices[r.starts[p]..r.starts[p + 1]];
    verts.len() == 4
        && verts
            .iter()
            .all(|v| v.normal == [0.0, 0.0, 1.0] && v.pos[2] == 0.0)
}

#[test]
fn tabletop_table_is_lambertian() {
    let r = tabletop(W, H);
    // The top-right corner is bare table, right of every object.
    let top = px(&r.render([0.0, 0.0, 1.0]), W - 1, 0);
    let low = px(&r.render(dir(10.0, 0.0)), W - 1, 0);
    for k in 0..3 {
        let want = (tabletop::TABLE_ALBEDO[k] * FRAC_1_PI) as f32;
        assert!((top[k] - want).abs() < 1e-6, "{top:?}");
        let want = want * 10f32.to_radians().sin();
        assert!((low[k] - want).abs() < 1e-6, "{low:?}");
    }
}

#[test]
fn tabletop_low_light_casts_long_hard_shadows() {
    let r = tabletop(W, H);
    let SceneData::Tabletop(scene) = &r.scene else {
        unreachable!()
    };
    let top = r.render([0.0, 0.0, 1.0]);
    let at = |img: &RgbImage, x: f64, y: f64| {
        let (i, j) = scene.pixel_of(x, y);
        lum(px(img, i, j))
    };
    // The pillar stands at (0.3, 0.55), 0.75 high. A light from +x (image
    // right) at 10° throws its shadow to the left, 4 units long; one from +y
    // (image up) throws it downwards.
    let from_right = r.render(dir(10.0, 0.0));
    assert_eq!(at(&from_right, 0.05, 0.55), 0.0);
    assert_eq!(at(&from_right, -1.2, 0.55), 0.0);
    assert!(at(&from_right, 0.55, 0.55) > 0.02);
    let from_top = r.render(dir(10.0, 90.0));
    assert_eq!(at(&from_top, 0.3, 0.3), 0.0);
    assert!(at(&from_top, 0.3, 0.8) > 0.02);
    for (x, y) in [(0.05, 0.55), (0.55, 0.55), (0.3, 0.3), (0.3, 0.8)] {
        assert!(at(&top, x, y) > 0.3, "({x}, {y}) unlit from above");
    }
    // Over the whole image: many table pixels lit from the zenith are in
    // full shadow under the low light, far fewer under a high one.
    let shadowed = |img: &RgbImage| {
        (0..W * H)
            .filter(|&p| {
                on_table(&r, p)
                    && lum(px(&top, p % W, p / W)) > 0.3
                    && lum(px(img, p % W, p / W)) == 0.0
            })
            .count()
    };
    let (low, high) = (shadowed(&from_right), shadowed(&r.render(dir(70.0, 0.0))));
    assert!(low >= W * H / 5, "{low} shadowed table pixels at 10°");
    assert!(high >= 5 && high * 4 < low, "{high} at 70°, {low} at 10°");
}

#[test]
fn tabletop_glossy_ball_has_a_sharp_highlight_where_the_light_mirrors() {
    let (w, h) = (80, 60);
    let r = tabletop(w, h);
    let SceneData::Tabletop(scene) = &r.scene else {
        unreachable!()
    };
    let (bx, by, br) = tabletop::BALL;
    for (elevation, azimuth) in [(40.0, 200.0), (60.0, 30.0), (25.0, 290.0)] {
        let l = dir(elevation, azimuth);
        let img = r.render(l);
        let (mut ball_max, mut ball_at, mut table_max) = (0.0f32, 0, 0.0f32);
        for p in 0..w * h {
            let verts = &r.vertices[r.starts[p]..r.starts[p + 1]];
            let v = lum(px(&img, p % w, p / w));
            if on_table(&r, p) {
                table_max = table_max.max(v);
            } else if verts
                .iter()
                .all(|v| (v.pos[0] as f64 - bx).hypot(v.pos[1] as f64 - by) < br)
                && v > ball_max
            {
                (ball_max, ball_at) = (v, p);
            }
        }
        assert!(
            ball_max > 5.0 * table_max,
            "{elevation}° {azimuth}°: ball {ball_max}, table {table_max}"
        );
        // The brightest ball pixel sits where the normal halves the light
        // and the view (+z): r·h projected, within a pixel and a half.
        let half = (Vec3::from_array(l) + Vec3::new(0.0, 0.0, 1.0)).normalized();
        let want = scene.pixel_of(bx + br * half.x, by + br * half.y);
        let got = (ball_at % w, ball_at / w);
        let d = (got.0 as f64 - want.0 as f64).hypot(got.1 as f64 - want.1 as f64);
        assert!(
            d <= 1.5,
            "{elevation}° {azimuth}°: highlight at {got:?}, want {want:?}"
        );
    }
}
