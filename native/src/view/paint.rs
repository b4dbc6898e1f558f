//! Triangles in pixel space: thick lines, discs, rings, rectangles and bitmap text, flattened into one
//! vertex list (x, y, r, g, b, a as f32) that `render` uploads and draws with one pipeline. Geometry is
//! built on the CPU each frame (a few thousand vertices); glam does the vector arithmetic and the
//! world-to-pixel transforms.

use super::font;
use glam::{DAffine2, DVec2, Vec2};

pub type Rgba = [f32; 4];

/// `#rrggbb` as linear-in-the-byte RGBA (the target is not sRGB-encoded; see render.rs).
pub const fn hex(v: u32) -> Rgba {
    [
        ((v >> 16) & 0xff) as f32 / 255.0,
        ((v >> 8) & 0xff) as f32 / 255.0,
        (v & 0xff) as f32 / 255.0,
        1.0,
    ]
}

/// The demo page's sample colours (app.js `COLORS`).
pub const COLORS: [u32; 16] = [
    0x1f77b4, 0xff7f0e, 0x2ca02c, 0xd62728, 0x9467bd, 0x8c564b, 0xe377c2, 0x17becf, 0xbcbd22,
    0x393b79, 0xe6550d, 0x31a354, 0xad494a, 0x6b6ecf, 0x843c39, 0x637939,
];

pub fn sample_color(i: usize) -> Rgba {
    hex(COLORS[i % COLORS.len()])
}

/// One frame's geometry: `clipped` vertices first (drawn with the plot's scissor rectangle), then the
/// rest (panel and status line, unclipped).
#[derive(Default)]
pub struct Canvas {
    pub w: u32,
    pub h: u32,
    pub verts: Vec<f32>,
    /// Vertices (not floats) drawn with `clip`.
    pub clipped: u32,
    /// x, y, w, h in pixels.
    pub clip: [u32; 4],
}

const FLOATS: usize = 6;

impl Canvas {
    pub fn new(w: u32, h: u32) -> Self {
        Canvas {
            w,
            h,
            verts: Vec::with_capacity(64 * 1024),
            clipped: 0,
            clip: [0, 0, w, h],
        }
    }

    pub fn vertex_count(&self) -> u32 {
        (self.verts.len() / FLOATS) as u32
    }

    /// Everything so far is drawn inside `clip` (x, y, w, h).
    pub fn end_clipped(&mut self, clip: [u32; 4]) {
        self.clipped = self.vertex_count();
        self.clip = clip;
    }

    fn v(&mut self, p: Vec2, c: Rgba) {
        self.verts
            .extend_from_slice(&[p.x, p.y, c[0], c[1], c[2], c[3]]);
    }

    pub fn tri(&mut self, a: Vec2, b: Vec2, c: Vec2, col: Rgba) {
        self.v(a, col);
        self.v(b, col);
        self.v(c, col);
    }

    pub fn quad(&mut self, a: Vec2, b: Vec2, c: Vec2, d: Vec2, col: Rgba) {
        self.tri(a, b, c, col);
        self.tri(a, c, d, col);
    }

    pub fn rect(&mut self, x: f32, y: f32, w: f32, h: f32, col: Rgba) {
        let (a, c) = (Vec2::new(x, y), Vec2::new(x + w, y + h));
        self.quad(a, Vec2::new(c.x, a.y), c, Vec2::new(a.x, c.y), col);
    }

    pub fn rect_stroke(&mut self, x: f32, y: f32, w: f32, h: f32, lw: f32, col: Rgba) {
        self.rect(x, y, w, lw, col);
        self.rect(x, y + h - lw, w, lw, col);
        self.rect(x, y, lw, h, col);
        self.rect(x + w - lw, y, lw, h, col);
    }

    /// A segment `w` pixels wide (butt ends).
    pub fn line(&mut self, a: Vec2, b: Vec2, w: f32, col: Rgba) {
        let d = b - a;
        let len = d.length();
        if len.is_nan() || len <= 1e-6 {
            return;
        }
        let n = Vec2::new(-d.y, d.x) / len * (w / 2.0);
        self.quad(a + n, b + n, b - n, a - n, col);
    }

    pub fn disc(&mut self, c: Vec2, r: f32, col: Rgba) {
        let segs = ((r * 2.0) as usize).clamp(8, 48);
        let mut prev = c + Vec2::new(r, 0.0);
        for i in 1..=segs {
            let t = i as f32 / segs as f32 * std::f32::consts::TAU;
            let p = c + Vec2::new(t.cos(), t.sin()) * r;
            self.tri(c, prev, p, col);
            prev = p;
        }
    }

    pub fn ring(&mut self, c: Vec2, r: f32, w: f32, col: Rgba) {
        let segs = ((r * 2.0) as usize).clamp(16, 64);
        let (ri, ro) = (r - w / 2.0, r + w / 2.0);
        for i in 0..segs {
            let t0 = i as f32 / segs as f32 * std::f32::consts::TAU;
            let t1 = (i + 1) as f32 / segs as f32 * std::f32::consts::TAU;
            let (u0, u1) = (Vec2::new(t0.cos(), t0.sin()), Vec2::new(t1.cos(), t1.sin()));
            self.quad(c + u0 * ri, c + u0 * ro, c + u1 * ro, c + u1 * ri, col);
        }
    }

    /// A polyline `w` wide with round joins and caps (opaque colours only: joins overlap).
    pub fn polyline(&mut self, pts: &[Vec2], w: f32, col: Rgba) {
        for s in pts.windows(2) {
            self.line(s[0], s[1], w, col);
        }
        if w >= 2.5 {
            for &p in pts {
                self.disc(p, w / 2.0, col);
            }
        }
    }

    /// Text in the 6x13 bitmap font, `scale` pixels per font pixel, top-left at (x, y). Returns the
    /// width drawn.
    pub fn text(&mut self, x: f32, y: f32, s: &str, scale: f32, col: Rgba) -> f32 {
        let mut cx = x;
        for ch in s.chars() {
            let code = ch as u32;
            let g = if (32..127).contains(&code) {
                &font::GLYPHS[(code - 32) as usize]
            } else {
                &font::GLYPHS[(b'?' - 32) as usize]
            };
            for (row, bits) in g.iter().enumerate() {
                // Runs of set pixels become one rectangle each.
                let mut col_i = 0;
                while col_i < font::W {
                    if bits >> (font::W - 1 - col_i) & 1 == 1 {
                        let start = col_i;
                        while col_i < font::W && bits >> (font::W - 1 - col_i) & 1 == 1 {
                            col_i += 1;
                        }
                        self.rect(
                            cx + start as f32 * scale,
                            y + row as f32 * scale,
                            (col_i - start) as f32 * scale,
                            scale,
                            col,
                        );
                    } else {
                        col_i += 1;
                    }
                }
            }
            cx += font::W as f32 * scale;
        }
        cx - x
    }
}

/// World [-1, 1]^2 (y up) onto a square of `size` pixels at (`left`, `top`) (y down), as the page's
/// `geom()`: px(x) = left + (x + 1) / 2 * size, py(y) = top + (1 - y) / 2 * size.
pub fn plot_transform(left: f64, top: f64, size: f64) -> DAffine2 {
    DAffine2::from_translation(DVec2::new(left + size / 2.0, top + size / 2.0))
        * DAffine2::from_scale(DVec2::new(size / 2.0, -size / 2.0))
}

pub fn to_px(t: &DAffine2, p: [f64; 2]) -> Vec2 {
    t.transform_point2(DVec2::new(p[0], p[1])).as_vec2()
}
