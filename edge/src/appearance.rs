//! The appearance descriptor of a detection (issue 18): 20 bits a box sends with each
//! detection so the host can tell two workers apart when geometry cannot (two people who
//! walked side by side re-emerging from an occlusion 0.5 m apart).
//!
//! Three horizontal bands of the (undistorted) box — head 0–12 % (a helmet), upper 22–50 %
//! (a vest), lower 58–90 % (trousers) — are sampled on a fixed 4 × 3 grid each, in the
//! central 40 % of the box's width (the body, not the background beside it). Each band gives
//! the median chromaticity `r/(r+g+b)`, `g/(r+g+b)` of its 12 samples (a median: a stray
//! background pixel does not move it); the wire form ([`protocol::Appearance`]) is the vest
//! at 4 bits per coordinate, helmet and trousers at 3. A fixed number of samples makes the
//! cost and the result independent of the box's size; chromaticity is unchanged by a global
//! change of light (sun, cloud, exposure). Sampling goes through the lens when the
//! detector's boxes are in the undistorted image and the frame is raw, so no undistorted
//! frame is made for it.

use geometry::nalgebra::Point2;
use geometry::undistort::UndistortLens;
use protocol::{Appearance, AppearanceBands};

/// Boxes shorter than this many pixels get [`Appearance::NONE`]: their bands would be less
/// than a pixel high.
pub const MIN_BOX_HEIGHT_PX: f32 = 12.0;

/// Vertical bands `[top, bottom]` as fractions of the box height: head, upper, lower.
const BANDS: [[f32; 2]; 3] = [[0.0, 0.12], [0.22, 0.50], [0.58, 0.90]];
/// Sample columns as fractions of the box width (the central 40 %).
const COLUMNS: [f32; 4] = [0.30, 0.433, 0.567, 0.70];
/// Sample rows per band.
const ROWS: usize = 3;
const SAMPLES: usize = COLUMNS.len() * ROWS;

/// The descriptor of the box `bbox` (`[x0, y0, x1, y1]`, pixels of the image `sample`
/// reads; pixel centres at +0.5) with `sample(x, y)` returning the colour at a point of that
/// image, or `None` outside it.
pub fn describe_with(
    bbox: [f32; 4],
    mut sample: impl FnMut(f32, f32) -> Option<[u8; 3]>,
) -> Appearance {
    let [x0, y0, x1, y1] = bbox;
    let (w, h) = (x1 - x0, y1 - y0);
    if !(h >= MIN_BOX_HEIGHT_PX && w > 0.0) {
        return Appearance::NONE;
    }
    let mut chroma = [[0f32; 2]; 3];
    for (band, out) in BANDS.iter().zip(chroma.iter_mut()) {
        let mut r = [0f32; SAMPLES];
        let mut g = [0f32; SAMPLES];
        let mut n = 0;
        for row in 0..ROWS {
            let fy = band[0] + (band[1] - band[0]) * (row as f32 + 0.5) / ROWS as f32;
            for fx in COLUMNS {
                let Some(px) = sample(x0 + fx * w, y0 + fy * h) else {
                    continue;
                };
                let [pr, pg, pb] = px.map(f32::from);
                let s = pr + pg + pb;
                // A black pixel has no chromaticity: grey by convention.
                let (cr, cg) = if s > 0.0 {
                    (pr / s, pg / s)
                } else {
                    (1.0 / 3.0, 1.0 / 3.0)
                };
                r[n] = cr;
                g[n] = cg;
                n += 1;
            }
        }
        if n == 0 {
            return Appearance::NONE;
        }
        *out = [median(&mut r[..n]), median(&mut g[..n])];
    }
    let [head, upper, lower] = chroma;
    Appearance::encode(&AppearanceBands { upper, head, lower })
}

/// The descriptor of `bbox` in `img` itself (a camera without undistortion, or an
/// undistorted frame that exists anyway).
pub fn describe_image(img: &image::RgbImage, bbox: [f32; 4]) -> Appearance {
    let (w, h) = img.dimensions();
    describe_with(bbox, |x, y| {
        let (xi, yi) = (x.floor(), y.floor());
        (xi >= 0.0 && yi >= 0.0 && (xi as u32) < w && (yi as u32) < h)
            .then(|| img.get_pixel(xi as u32, yi as u32).0)
    })
}

/// The descriptor of `bbox`, given in the undistorted image of `lens`, sampled from the raw
/// frame `raw` through the lens (no undistorted frame needed).
pub fn describe_raw(raw: &image::RgbImage, lens: &UndistortLens, bbox: [f32; 4]) -> Appearance {
    let (w, h) = raw.dimensions();
    describe_with(bbox, |x, y| {
        // Pixel edges at integers here, centres at integers in the lens (OpenCV).
        let p = lens.raw_from_undistorted(Point2::new(f64::from(x) - 0.5, f64::from(y) - 0.5));
        let (xi, yi) = ((p.x + 0.5).floor(), (p.y + 0.5).floor());
        (xi >= 0.0 && yi >= 0.0 && xi < f64::from(w) && yi < f64::from(h))
            .then(|| raw.get_pixel(xi as u32, yi as u32).0)
    })
}

fn median(v: &mut [f32]) -> f32 {
    v.sort_unstable_by(f32::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use geometry::{Camera, Distortion, Intrinsics};
    use proptest::prelude::*;

    /// A worker drawn as three bands on a grey background, box `bbox`.
    fn worker_image(
        size: (u32, u32),
        bbox: [u32; 4],
        helmet: [u8; 3],
        vest: [u8; 3],
        trousers: [u8; 3],
        light: f32,
    ) -> image::RgbImage {
        let [x0, y0, x1, y1] = bbox;
        let h = (y1 - y0) as f32;
        image::RgbImage::from_fn(size.0, size.1, |x, y| {
            let c = if x >= x0 && x < x1 && y >= y0 && y < y1 {
                let f = (y - y0) as f32 / h;
                if f < 0.15 {
                    helmet
                } else if f < 0.52 {
                    vest
                } else {
                    trousers
                }
            } else {
                [120, 120, 110]
            };
            image::Rgb(c.map(|v| (f32::from(v) * light).min(255.0) as u8))
        })
    }

    const ORANGE: [u8; 3] = [250, 120, 20];
    const LIME: [u8; 3] = [160, 225, 40];
    const WHITE: [u8; 3] = [240, 240, 240];
    const NAVY: [u8; 3] = [40, 50, 90];

    #[test]
    fn bands_give_the_colours_of_helmet_vest_and_trousers() {
        let img = worker_image((200, 200), [80, 20, 110, 120], WHITE, ORANGE, NAVY, 1.0);
        let a = describe_image(&img, [80.0, 20.0, 110.0, 120.0]);
        let b = a.bands().unwrap();
        // White: grey chromaticity; orange: red-heavy; navy: blue-heavy (r', g' small).
        assert!((b.head[0] - 1.0 / 3.0).abs() < 0.08, "{b:?}");
        assert!(b.upper[0] > 0.55 && b.upper[1] < 0.35, "{b:?}");
        assert!(b.lower[0] < 0.3 && b.lower[1] < 0.3, "{b:?}");
    }

    #[test]
    fn scale_and_light_do_not_change_the_descriptor() {
        let big = worker_image((400, 400), [150, 40, 210, 240], WHITE, LIME, NAVY, 1.0);
        let small = worker_image((400, 400), [150, 40, 165, 90], WHITE, LIME, NAVY, 0.6);
        let a = describe_image(&big, [150.0, 40.0, 210.0, 240.0]);
        let b = describe_image(&small, [150.0, 40.0, 165.0, 90.0]);
        let (ba, bb) = (a.bands().unwrap(), b.bands().unwrap());
        for (x, y) in [
            (ba.upper, bb.upper),
            (ba.head, bb.head),
            (ba.lower, bb.lower),
        ] {
            assert!(
                (x[0] - y[0]).abs() <= 0.15 && (x[1] - y[1]).abs() <= 0.15,
                "{ba:?} vs {bb:?}"
            );
        }
        assert_eq!(a.0 >> 12, b.0 >> 12, "the vest's 8 bits");
        // A different vest is a different descriptor.
        let other = worker_image((400, 400), [150, 40, 210, 240], WHITE, ORANGE, NAVY, 1.0);
        assert_ne!(
            describe_image(&other, [150.0, 40.0, 210.0, 240.0]).0 >> 12,
            a.0 >> 12
        );
    }

    #[test]
    fn tiny_or_empty_boxes_have_no_descriptor() {
        let img = worker_image((50, 50), [10, 10, 14, 20], WHITE, ORANGE, NAVY, 1.0);
        assert_eq!(
            describe_image(&img, [10.0, 10.0, 14.0, 20.0]),
            Appearance::NONE
        );
        assert_eq!(
            describe_image(&img, [10.0, 10.0, 10.0, 40.0]),
            Appearance::NONE
        );
        // Entirely outside the image.
        assert_eq!(
            describe_image(&img, [100.0, 100.0, 120.0, 140.0]),
            Appearance::NONE
        );
        assert!(!Appearance::NONE.is_some());
    }

    #[test]
    fn raw_sampling_through_the_lens_matches_the_undistorted_image() {
        // A camera with distortion; the worker drawn in the raw frame at the raw position of
        // its undistorted box, large enough that the bands keep their colours.
        let camera = Camera {
            width: 320,
            height: 240,
            k: Intrinsics {
                fx: 250.0,
                fy: 250.0,
                cx: 159.5,
                cy: 119.5,
            },
            dist: Distortion::from_array([-0.2, 0.05, 0.0, 0.0, 0.0]),
        };
        let k = camera.k;
        let lens = UndistortLens::new(camera, k);
        let und = [40.0f32, 30.0, 80.0, 150.0];
        let corner = |x: f32, y: f32| {
            lens.raw_from_undistorted(Point2::new(f64::from(x) - 0.5, f64::from(y) - 0.5))
        };
        let (a, b) = (corner(und[0], und[1]), corner(und[2], und[3]));
        let raw_box = [a.x as u32, a.y as u32, b.x as u32 + 1, b.y as u32 + 1];
        let raw = worker_image((320, 240), raw_box, WHITE, ORANGE, NAVY, 1.0);
        let through_lens = describe_raw(&raw, &lens, und);
        let straight = describe_image(&raw, raw_box.map(|v| v as f32));
        assert_eq!(through_lens.0 >> 12, straight.0 >> 12, "vest");
        assert_eq!(through_lens.0 & 63, straight.0 & 63, "trousers");
    }

    proptest! {
        #[test]
        fn encode_decode_round_trips_within_a_step(
            c in proptest::array::uniform3((0.0f32..0.6, 0.0f32..0.4)),
        ) {
            let bands = AppearanceBands { upper: [c[0].0, c[0].1], head: [c[1].0, c[1].1], lower: [c[2].0, c[2].1] };
            let a = Appearance::encode(&bands);
            prop_assert!(a.is_some());
            prop_assert!(a.0 < 1 << Appearance::BITS);
            let back = a.bands().unwrap();
            for (x, y, step) in [(back.upper, bands.upper, 15.0), (back.head, bands.head, 7.0), (back.lower, bands.lower, 7.0)] {
                prop_assert!((x[0] - y[0]).abs() <= 0.5 / step + 1e-6);
                prop_assert!((x[1] - y[1]).abs() <= 0.5 / step + 1e-6);
            }
        }

        #[test]
        fn any_box_on_any_image_is_safe(
            bbox in proptest::array::uniform4(-50.0f32..250.0),
        ) {
            let img = worker_image((100, 80), [20, 10, 40, 70], WHITE, ORANGE, NAVY, 1.0);
            let _ = describe_image(&img, bbox);
        }
    }
}
