//! Renderer checks against values computed by hand, not stored snapshots.

mod support;

use render::gpu::{Frame, Outputs, Renderer, View};
use render::{load_scene, Camera, Pose};
use support::*;

fn render_one(path: &std::path::Path, camera: &Camera, pose: Pose) -> Frame {
    let scene = load_scene(path).unwrap();
    let mut r = Renderer::new(gpu());
    let s = r.upload(&scene).unwrap();
    r.render(camera, &[View { scene: &s, pose }], Outputs::ALL)
        .unwrap()
        .remove(0)
}

/// A 16×16 RGB view from the origin, looking down -z.
fn rgb_at_origin(r: &mut Renderer, s: &render::gpu::GpuScene) -> Frame {
    r.render(
        &Camera::with_size(16, 16),
        &[View {
            scene: s,
            pose: Pose::new(0.0, 0.0, 0.0),
        }],
        Outputs::RGB,
    )
    .unwrap()
    .remove(0)
}

#[test]
fn depth_of_a_wall_is_its_distance_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = GltfBuilder::default();
    let m = b.unlit([90, 90, 90]);
    let q = b.quad(wall_facing_camera(-50.0, 50.0, -50.0, 50.0, -3.0), m);
    b.node("wall", "Wall", vec![q]);
    let path = b.write(dir.path(), "wall");
    for (w, h, hfov) in [(64, 64, 79.0), (160, 90, 100.0)] {
        let cam = Camera {
            width: w,
            height: h,
            hfov,
            ..Camera::default()
        };
        let f = render_one(&path, &cam, Pose::new(0.0, 0.0, 0.0));
        for &d in f.depth.as_ref().unwrap() {
            assert!((d - 3.0).abs() < 0.03, "depth {d}, expected 3.0");
        }
        // Turned 30°: the optical axis meets the plane at 3 / cos 30°.
        let f = render_one(&path, &cam, Pose::new(0.0, 0.0, 30.0));
        let d = f.depth.as_ref().unwrap();
        let centre = d[(h / 2 * w + w / 2) as usize];
        let expected = 3.0 / 30f32.to_radians().cos();
        assert!(
            (centre - expected).abs() / expected < 0.01,
            "{centre} vs {expected}"
        );
    }
}

#[test]
fn unlit_colour_comes_back_exact_in_srgb() {
    let dir = tempfile::tempdir().unwrap();
    for rgb in [[200u8, 30, 90], [17, 128, 255], [1, 2, 3], [128, 128, 128]] {
        let mut b = GltfBuilder::default();
        let m = b.unlit(rgb);
        let q = b.quad(wall_facing_camera(-50.0, 50.0, -50.0, 50.0, -2.0), m);
        b.node("wall", "Wall", vec![q]);
        let path = b.write(dir.path(), "flat");
        let f = render_one(&path, &Camera::with_size(32, 32), Pose::new(0.0, 0.0, 0.0));
        for px in f.rgb.as_ref().unwrap().chunks(3) {
            assert_eq!(px, rgb, "sRGB {rgb:?} came back as {px:?}");
        }
    }
}

#[test]
fn mask_matches_the_projected_footprint_and_image_is_upright() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = GltfBuilder::default();
    let floor_mat = b.unlit([255, 0, 0]);
    let box_mat = b.unlit([0, 255, 0]);
    let fq = b.quad(floor(20.0, 0.0), floor_mat);
    b.node("floor", "Floor", vec![fq]);
    // A panel 4 m ahead, centred 0.4 m right and 0.2 m above the eye.
    let (cx, cy, hx, hy, d) = (0.4f32, 0.2f32, 0.5f32, 0.3f32, 4.0f32);
    let eye = 1.5;
    let pq = b.quad(
        wall_facing_camera(cx - hx, cx + hx, eye + cy - hy, eye + cy + hy, -d),
        box_mat,
    );
    b.node("panel", "Television", vec![pq]);
    let path = b.write(dir.path(), "panel");
    let cam = Camera {
        width: 96,
        height: 72,
        hfov: 79.0,
        ..Camera::default()
    };
    let f = render_one(&path, &cam, Pose::new(0.0, 0.0, 0.0));
    let scene = load_scene(&path).unwrap();
    let panel_id = scene
        .instances
        .iter()
        .find(|i| i.category == "Television")
        .unwrap()
        .id;
    let floor_id = scene
        .instances
        .iter()
        .find(|i| i.category == "Floor")
        .unwrap()
        .id;
    let mask = f.mask.as_ref().unwrap();
    let tx = (cam.hfov.to_radians() / 2.0).tan();
    let ty = (cam.vfov() / 2.0).tan();
    let (mut inside, mut checked) = (0, 0);
    for py in 0..cam.height {
        for px in 0..cam.width {
            let nx = (px as f32 + 0.5) / cam.width as f32 * 2.0 - 1.0;
            let ny = 1.0 - (py as f32 + 0.5) / cam.height as f32 * 2.0;
            let (x, y) = (nx * tx * d, ny * ty * d);
            // Pixels whose centre lies within a tenth of a pixel of an edge may go either way.
            let margin = 0.1 * 2.0 * tx * d / cam.width as f32;
            let ex = (x - cx).abs() - hx;
            let ey = (y - cy).abs() - hy;
            if ex.abs() < margin || ey.abs() < margin {
                continue;
            }
            checked += 1;
            let expect_panel = ex < 0.0 && ey < 0.0;
            let got = mask[(py * cam.width + px) as usize];
            assert_eq!(got == panel_id, expect_panel, "pixel ({px},{py}) id {got}");
            inside += expect_panel as usize;
        }
    }
    assert!(
        inside > 100 && checked > 6000,
        "inside {inside} checked {checked}"
    );
    // Upright: the floor fills the bottom row, the sky (nothing) the top row.
    let w = cam.width as usize;
    assert!(mask[mask.len() - w..].iter().all(|&id| id == floor_id));
    assert!(mask[..w].iter().all(|&id| id == 0));
    let rgb = f.rgb.as_ref().unwrap();
    assert_eq!(&rgb[rgb.len() - 3..], &[255, 0, 0]);
    assert_eq!(&rgb[..3], &[0, 0, 0]);
    assert!(
        f.depth.as_ref().unwrap()[..w].iter().all(|&d| d == 0.0),
        "no hit reads depth 0"
    );
}

#[test]
fn textured_quad_shows_its_texture() {
    // A 4×4 texture of distinct colours, filling the view exactly.
    let colours: Vec<[u8; 3]> = (0..16u8)
        .map(|i| [i * 16, 255 - i * 13, (i * 71) % 255])
        .collect();
    let mut img = image::RgbImage::new(4, 4);
    for (i, c) in colours.iter().enumerate() {
        img.put_pixel(i as u32 % 4, i as u32 / 4, image::Rgb(*c));
    }
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut b = GltfBuilder::default();
    let m = b.unlit_textured(&png);
    let cam = Camera {
        width: 64,
        height: 64,
        hfov: 90.0,
        ..Camera::default()
    };
    // hfov 90 at distance 1: the view spans x, y in [-1, 1] around the eye.
    let q = b.quad(wall_facing_camera(-1.0, 1.0, 0.5, 2.5, -1.0), m);
    b.node("poster", "Poster", vec![q]);
    let path = b.write(dir.path(), "poster");
    let f = render_one(&path, &cam, Pose::new(0.0, 0.0, 0.0));
    let rgb = f.rgb.as_ref().unwrap();
    for (i, c) in colours.iter().enumerate() {
        let (tx, ty) = (i as u32 % 4, i as u32 / 4);
        let (px, py) = (tx * 16 + 8, ty * 16 + 8);
        let at = ((py * 64 + px) * 3) as usize;
        assert_eq!(&rgb[at..at + 3], c, "texel ({tx},{ty})");
    }
}

/// A lit room with a few objects, seen from many poses.
fn room(dir: &std::path::Path) -> std::path::PathBuf {
    let mut b = GltfBuilder::default();
    let mats: Vec<usize> = [[200, 180, 150], [90, 120, 200], [220, 60, 40]]
        .iter()
        .map(|&c| b.unlit(c))
        .collect();
    let fq = b.quad(floor(5.0, 0.0), mats[0]);
    b.node("floor", "Floor", vec![fq]);
    for (k, z) in [-5.0f32, 5.0].iter().enumerate() {
        let q = b.quad(wall_facing_camera(-5.0, 5.0, 0.0, 3.0, *z), mats[1]);
        b.node(&format!("wall{k}"), "Wall", vec![q]);
    }
    for k in 0..4 {
        let x = -3.0 + 2.0 * k as f32;
        let q = b.quad(wall_facing_camera(x, x + 0.6, 0.0, 1.8, -2.0), mats[2]);
        b.node(&format!("box{k}"), "Box", vec![q]);
    }
    b.write(dir, "room")
}

#[test]
fn batches_equal_single_views_and_reruns_are_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let path = room(dir.path());
    let scene = load_scene(&path).unwrap();
    let cam = Camera::with_size(40, 30);
    let poses: Vec<Pose> = (0..17)
        .map(|i| Pose::new(-2.0 + 0.25 * i as f32, 1.0, 23.0 * i as f32))
        .collect();

    let mut r = Renderer::new(gpu());
    let s = r.upload(&scene).unwrap();
    let views: Vec<View> = poses.iter().map(|&pose| View { scene: &s, pose }).collect();
    let batch = r.render(&cam, &views, Outputs::ALL).unwrap();
    assert_eq!(batch.len(), 17);
    for (i, v) in views.iter().enumerate() {
        let single = r
            .render(&cam, std::slice::from_ref(v), Outputs::ALL)
            .unwrap()
            .remove(0);
        // Every view is drawn at the same window coordinates whatever the
        // batch, so batched and single views agree to the byte.
        assert!(
            single == batch[i],
            "view {i} differs between batch and single"
        );
    }
    // Different views really differ (the atlas is not showing one tile 17 times).
    assert_ne!(batch[0].rgb, batch[8].rgb);

    let mut r2 = Renderer::new(gpu());
    let s2 = r2.upload(&scene).unwrap();
    let views2: Vec<View> = poses
        .iter()
        .map(|&pose| View { scene: &s2, pose })
        .collect();
    assert_eq!(r2.render(&cam, &views2, Outputs::ALL).unwrap(), batch);
}

#[test]
fn square_batches_of_six_views_are_not_black() {
    // wgpu's GL backend treats square textures with 6k layers as cube maps.
    let dir = tempfile::tempdir().unwrap();
    let scene = load_scene(&room(dir.path())).unwrap();
    let cam = Camera::with_size(32, 32);
    let poses: Vec<Pose> = (0..12)
        .map(|i| Pose::new(-2.0 + 0.25 * i as f32, 1.0, 23.0 * i as f32))
        .collect();
    for n in [6, 12] {
        let mut r = Renderer::new(gpu());
        let s = r.upload(&scene).unwrap();
        let views: Vec<View> = poses[..n]
            .iter()
            .map(|&pose| View { scene: &s, pose })
            .collect();
        let batch = r.render(&cam, &views, Outputs::RGB).unwrap();
        let single = r.render(&cam, &views[..1], Outputs::RGB).unwrap().remove(0);
        assert!(
            single == batch[0],
            "a batch of {n} differs from a single view"
        );
        assert!(
            batch[0].rgb.as_ref().unwrap().iter().any(|&c| c > 40),
            "a batch of {n} is black"
        );
    }
}

#[test]
fn outputs_select_what_is_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = room(dir.path());
    let scene = load_scene(&path).unwrap();
    let mut r = Renderer::new(gpu());
    let s = r.upload(&scene).unwrap();
    let f = rgb_at_origin(&mut r, &s);
    assert!(f.rgb.is_some() && f.depth.is_none() && f.mask.is_none());
    assert!(r
        .render(
            &Camera {
                hfov: 0.0,
                ..Camera::default()
            },
            &[],
            Outputs::RGB
        )
        .is_err());
}

/// The adapter's own limit, end to end: a scene file whose texture is one
/// texel wider than this GPU allows is refused at upload, naming the file
/// and the texture, and the renderer goes on rendering other scenes. (A
/// file cannot carry such a texture past the loader, which caps an image's
/// side below every adapter's limit, so the loaded scene is widened here.)
#[test]
fn a_texture_beyond_this_adapters_limit_is_refused_at_upload_naming_the_file() {
    let mut png = Vec::new();
    image::RgbImage::from_pixel(2, 2, image::Rgb([200, 10, 10]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut b = GltfBuilder::default();
    let m = b.unlit_textured(&png);
    let q = b.quad(wall_facing_camera(-1.0, 1.0, 0.5, 2.5, -1.0), m);
    b.node("poster", "Poster", vec![q]);
    let path = b.write(dir.path(), "poster");
    let scene = load_scene(&path).unwrap();
    let mut r = Renderer::new(gpu());
    let max = r.gpu().limits.max_texture_dimension_2d;
    let mut wide = scene.clone();
    wide.textures[0].width = max + 1;
    wide.textures[0].height = 1;
    wide.textures[0].rgba = vec![255; (max as usize + 1) * 4];
    let e = format!("{:#}", r.upload(&wide).err().expect("refused"));
    assert!(
        e.contains("poster") && e.contains("texture 0") && e.contains(&format!("{}x1", max + 1)),
        "{e}"
    );
    let s = r.upload(&scene).unwrap();
    let f = rgb_at_origin(&mut r, &s);
    assert!(f.rgb.as_ref().unwrap().iter().any(|&v| v > 0));
}
