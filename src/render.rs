//! Top-down PNG pictures of a maze, with trajectories drawn over it.
//!
//! World y points up in the picture: row 0 of the grid (the smallest y) is at the bottom.
//! Trajectory files are text: one point per line as `x y` or `x,y` (further columns are
//! ignored, so an observation CSV works), `#` starts a comment, a blank line starts a new
//! trajectory.

use std::path::Path;

use anyhow::{bail, Context, Result};
use sim_workers::maze::{Maze, CELL_SIZE};

/// Pixels per metre.
const SCALE: f64 = 12.0;

const WALL: [u8; 3] = [60, 64, 72];
const FREE: [u8; 3] = [238, 236, 230];
const GRID: [u8; 3] = [215, 212, 204];
const START: [u8; 3] = [196, 230, 196];
const GOAL: [u8; 3] = [246, 214, 170];
const PALETTE: [[u8; 3]; 6] =
    [[31, 119, 180], [214, 39, 40], [44, 160, 44], [148, 103, 189], [255, 127, 14], [23, 190, 207]];

/// An RGB picture of a maze with world-to-pixel mapping.
pub struct Picture {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
    origin: [f64; 2],
}

impl Picture {
    /// The maze drawn top-down: walls, free cells, the start cell and goal cells.
    pub fn of_maze(maze: &Maze) -> Picture {
        let (lo, hi) = maze.world_bounds();
        let width = ((hi[0] - lo[0]) * SCALE).round() as usize;
        let height = ((hi[1] - lo[1]) * SCALE).round() as usize;
        let mut pic = Picture { width, height, rgb: vec![0; width * height * 3], origin: lo };
        for i in 0..maze.rows() {
            for j in 0..maze.cols() {
                let colour = if maze.is_wall((i, j)) {
                    WALL
                } else if maze.start_cell() == Some((i, j)) {
                    START
                } else if maze.goal_cells().contains(&(i, j)) {
                    GOAL
                } else {
                    FREE
                };
                let c = Maze::cell_center((i, j));
                let h = CELL_SIZE / 2.0;
                pic.fill_rect([c[0] - h, c[1] - h], [c[0] + h, c[1] + h], colour);
                if !maze.is_wall((i, j)) {
                    pic.outline_rect([c[0] - h, c[1] - h], [c[0] + h, c[1] + h], GRID);
                }
            }
        }
        pic
    }

    fn to_px(&self, [x, y]: [f64; 2]) -> (f64, f64) {
        ((x - self.origin[0]) * SCALE, self.height as f64 - (y - self.origin[1]) * SCALE)
    }

    fn put(&mut self, px: i64, py: i64, c: [u8; 3]) {
        if px >= 0 && py >= 0 && (px as usize) < self.width && (py as usize) < self.height {
            let k = (py as usize * self.width + px as usize) * 3;
            self.rgb[k..k + 3].copy_from_slice(&c);
        }
    }

    fn fill_rect(&mut self, lo: [f64; 2], hi: [f64; 2], c: [u8; 3]) {
        let (x0, y1) = self.to_px(lo);
        let (x1, y0) = self.to_px(hi);
        for py in y0.round() as i64..y1.round() as i64 {
            for px in x0.round() as i64..x1.round() as i64 {
                self.put(px, py, c);
            }
        }
    }

    fn outline_rect(&mut self, lo: [f64; 2], hi: [f64; 2], c: [u8; 3]) {
        let (x0, y1) = self.to_px(lo);
        let (x1, y0) = self.to_px(hi);
        let (x0, x1, y0, y1) = (x0.round() as i64, x1.round() as i64 - 1, y0.round() as i64, y1.round() as i64 - 1);
        for px in x0..=x1 {
            self.put(px, y0, c);
            self.put(px, y1, c);
        }
        for py in y0..=y1 {
            self.put(x0, py, c);
            self.put(x1, py, c);
        }
    }

    /// A filled disc of `radius` pixels at world point `p`.
    pub fn dot(&mut self, p: [f64; 2], radius: f64, c: [u8; 3]) {
        let (cx, cy) = self.to_px(p);
        let r = radius.ceil() as i64;
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f64) <= radius * radius {
                    self.put(cx.round() as i64 + dx, cy.round() as i64 + dy, c);
                }
            }
        }
    }

    /// A line two pixels wide between world points.
    pub fn line(&mut self, a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
        let (ax, ay) = self.to_px(a);
        let (bx, by) = self.to_px(b);
        let n = ((bx - ax).abs().max((by - ay).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (ax + t * (bx - ax), ay + t * (by - ay));
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                self.put(x.floor() as i64 + dx, y.floor() as i64 + dy, c);
            }
        }
    }

    /// A trajectory as a polyline, with a disc at its start and a ring at its end.
    pub fn trajectory(&mut self, points: &[[f64; 2]], index: usize) {
        let c = PALETTE[index % PALETTE.len()];
        for w in points.windows(2) {
            self.line(w[0], w[1], c);
        }
        if let (Some(&first), Some(&last)) = (points.first(), points.last()) {
            self.dot(first, 4.0, c);
            self.dot(last, 5.0, [0, 0, 0]);
            self.dot(last, 3.0, c);
        }
    }

    /// A coverage heat map of `points` over the free cells: 0.5 m bins, colour by log count
    /// (pale yellow for few visits to dark red for the most); bins never visited keep the
    /// maze's colours.
    pub fn heat_map(&mut self, maze: &Maze, points: impl Iterator<Item = [f64; 2]>) {
        let bin = 0.5;
        let (lo, hi) = maze.world_bounds();
        let nx = ((hi[0] - lo[0]) / bin).ceil() as usize;
        let ny = ((hi[1] - lo[1]) / bin).ceil() as usize;
        let mut counts = vec![0u64; nx * ny];
        for [x, y] in points {
            let (bx, by) = (((x - lo[0]) / bin).floor(), ((y - lo[1]) / bin).floor());
            if bx >= 0.0 && by >= 0.0 && (bx as usize) < nx && (by as usize) < ny {
                counts[by as usize * nx + bx as usize] += 1;
            }
        }
        let max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
        for by in 0..ny {
            for bx in 0..nx {
                let c = counts[by * nx + bx];
                if c == 0 {
                    continue;
                }
                let t = ((c as f64).ln_1p() / max.ln_1p()).clamp(0.0, 1.0);
                let colour = [255.0 - 75.0 * t, 240.0 - 220.0 * t, 160.0 - 140.0 * t].map(|v| v.round() as u8);
                let x0 = lo[0] + bx as f64 * bin;
                let y0 = lo[1] + by as f64 * bin;
                self.fill_rect([x0, y0], [x0 + bin, y0 + bin], colour);
            }
        }
    }

    /// Per episode of a results file: the start (blue), the goal (black) and where it ended
    /// (green on success, red on failure).
    pub fn episodes(&mut self, episodes: &[crate::eval::EpisodeResult]) {
        for e in episodes {
            self.dot(e.start, 2.0, [31, 119, 180]);
            self.dot(e.goal, 2.0, [0, 0, 0]);
        }
        for e in episodes {
            let end = [e.final_position[0] as f64, e.final_position[1] as f64];
            self.dot(end, 3.0, if e.success { [44, 160, 44] } else { [214, 39, 40] });
        }
    }

    /// The free space coloured by landmark token (a colour per token, darker at the
    /// borders between landmarks), each used landmark's number at its centroid as a dot: the
    /// paper's Figure 4. Walls keep their colour.
    pub fn tokens(&mut self, maze: &Maze, landmarks: &learner::landmarks::Landmarks) {
        use learner::quantizer::Tokenizer;
        let mut xy = Vec::with_capacity(self.width * self.height);
        let mut at = Vec::with_capacity(self.width * self.height);
        for py in 0..self.height {
            for px in 0..self.width {
                let p = [
                    self.origin[0] + (px as f64 + 0.5) / SCALE,
                    self.origin[1] + (self.height as f64 - py as f64 - 0.5) / SCALE,
                ];
                if maze.free_cell_of(p).is_some() {
                    xy.push(p);
                    at.push(py * self.width + px);
                }
            }
        }
        let mut tok = vec![0u32; xy.len()];
        landmarks.tokenizer.tokens_of(&xy, &mut tok);
        let mut grid = vec![u32::MAX; self.width * self.height];
        for (&k, &t) in at.iter().zip(&tok) {
            grid[k] = t;
        }
        for (&k, &t) in at.iter().zip(&tok) {
            let (px, py) = (k % self.width, k / self.width);
            let border = (px + 1 < self.width && grid[k + 1] != t && grid[k + 1] != u32::MAX)
                || (py + 1 < self.height && grid[k + self.width] != t && grid[k + self.width] != u32::MAX);
            let c = token_colour(t);
            let c = if border { c.map(|v| (v as f64 * 0.55) as u8) } else { c };
            self.rgb[3 * k..3 * k + 3].copy_from_slice(&c);
        }
        for t in 0..landmarks.map.centroids.len() as u32 {
            if let Some(c) = landmarks.centroid(t) {
                self.dot(c, 2.5, [20, 20, 20]);
            }
        }
    }

    /// A plan drawn as a polyline through its landmarks' centroids.
    pub fn plan(&mut self, landmarks: &learner::landmarks::Landmarks, plan: &[u32], index: usize) {
        let points: Vec<[f64; 2]> = plan.iter().filter_map(|&t| landmarks.centroid(t)).collect();
        self.trajectory(&points, index);
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Writes the picture as PNG through a temporary file renamed into place.
    pub fn save(&self, path: &Path) -> Result<()> {
        save_png(path, self.width, self.height, &self.rgb)
    }
}

/// Writes 8-bit RGB pixels (`width x height`, row-major from the top) as PNG through a
/// temporary file renamed into place.
pub fn save_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    crate::write_atomically(path, |w| {
        let mut enc = png::Encoder::new(w, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(rgb)?;
        writer.finish()?;
        Ok(())
    })
}

/// A distinct, light colour per token (golden-ratio hues).
fn token_colour(t: u32) -> [u8; 3] {
    let h = (t as f64 * 0.618_033_988_75).fract() * 6.0;
    let (s, v) = (0.45 + 0.2 * ((t * 7 % 3) as f64 / 2.0), 0.95 - 0.12 * ((t * 5 % 2) as f64));
    let f = h.fract();
    let (p, q, u) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match h as u32 {
        0 => (v, u, p),
        1 => (q, v, p),
        2 => (p, v, u),
        3 => (p, q, v),
        4 => (u, p, v),
        _ => (v, p, q),
    };
    [r, g, b].map(|c| (c * 255.0).round() as u8)
}

/// Reads a trajectory file (see the module doc) into trajectories of (x, y) points.
pub fn read_trajectories(path: &Path) -> Result<Vec<Vec<[f64; 2]>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading trajectory file {}", path.display()))?;
    let mut out: Vec<Vec<[f64; 2]>> = vec![Vec::new()];
    for (n, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            if !out.last().unwrap().is_empty() {
                out.push(Vec::new());
            }
            continue;
        }
        let fields: Vec<&str> = line.split(|c: char| c == ',' || c.is_whitespace()).filter(|f| !f.is_empty()).collect();
        if fields.len() < 2 {
            bail!("{}: line {}: expected `x y` or `x,y`, got {raw:?}", path.display(), n + 1);
        }
        let parse = |f: &str, what: &str| -> Result<f64> {
            let v: f64 = f
                .parse()
                .map_err(|_| anyhow::anyhow!("{}: line {}: {what} {f:?} is not a number", path.display(), n + 1))?;
            if !v.is_finite() {
                bail!("{}: line {}: {what} is {v}", path.display(), n + 1);
            }
            Ok(v)
        };
        let p = [parse(fields[0], "x")?, parse(fields[1], "y")?];
        out.last_mut().unwrap().push(p);
    }
    out.retain(|t| !t.is_empty());
    if out.is_empty() {
        bail!("{}: no points", path.display());
    }
    Ok(out)
}
