//! Maze grids: parsing and validation of the text format, the built-in mazes, the
//! cell <-> world mapping, and graph queries over free cells (BFS distances, shortest-path
//! steps, vertex cells, connected components).
//!
//! Text format (one line per grid row, the first line is row 0, the smallest y):
//! `#` wall, `.` free, `r` the standard start cell, `g` a goal cell (the candidate goals of
//! "play" datasets). Cell (row i, column j) has its centre at world (x, y) = (4j - 4, 4i - 4):
//! cell (1, 1) is the origin and cells are 4 m wide, as in D4RL and OGBench.

use std::collections::VecDeque;
use std::path::Path;

/// Side of one maze cell in metres.
pub const CELL_SIZE: f64 = 4.0;

/// A grid cell as (row i, column j).
pub type Cell = (usize, usize);

/// Why a maze text was rejected. Lines and columns are 1-based positions in the text.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MazeError {
    #[error("maze `{name}`: the map is empty (no grid rows)")]
    Empty { name: String },
    #[error("maze `{name}`: line {line} is empty inside the grid")]
    BlankRow { name: String, line: usize },
    #[error("maze `{name}`: line {line} has {width} columns, expected {expected} like line {first_line} (rows must have equal width)")]
    Ragged { name: String, line: usize, width: usize, expected: usize, first_line: usize },
    #[error("maze `{name}`: unknown character {ch:?} at line {line}, column {column} (allowed: '#' wall, '.' free, 'r' start, 'g' goal)")]
    UnknownChar { name: String, line: usize, column: usize, ch: char },
    #[error("maze `{name}`: the border is open at line {line}, column {column} (every border cell must be '#')")]
    OpenBorder { name: String, line: usize, column: usize },
    #[error("maze `{name}`: the grid must be at least 3 x 3, got {rows} x {cols}")]
    TooSmall { name: String, rows: usize, cols: usize },
    #[error("maze `{name}`: no free cell")]
    NoFreeCell { name: String },
    #[error("maze `{name}`: more than one start cell 'r' (line {line}, column {column} and line {other_line}, column {other_column})")]
    MultipleStarts { name: String, line: usize, column: usize, other_line: usize, other_column: usize },
    #[error("maze `{name}`: free cells form {} connected components, they must form one: {}", .components.len(), describe_components(.components))]
    Disconnected { name: String, components: Vec<Vec<Cell>> },
    #[error("maze file {path}: {message}")]
    Io { path: String, message: String },
}

fn describe_components(components: &[Vec<Cell>]) -> String {
    components
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let (i, j) = c[0];
            format!(
                "component {} has {} cells, first at line {}, column {} (cell ({i},{j}))",
                k + 1,
                c.len(),
                i + 1,
                j + 1
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// A built-in maze: its grid and the facts of the benchmark it comes from.
#[derive(Debug)]
pub struct BuiltinMaze {
    pub name: &'static str,
    pub text: &'static str,
    /// The D4RL evaluation goal cell (start is the `r` cell); `None` where D4RL has no task.
    pub d4rl_goal: Option<Cell>,
    /// OGBench's five evaluation tasks (start cell, goal cell); empty where OGBench has none.
    pub ogbench_tasks: &'static [(Cell, Cell)],
    /// Episode limit in env steps (see [`default_episode_limit`] for giant and extreme).
    pub episode_limit: u32,
    pub origin: &'static str,
}

/// The built-in mazes, in size order.
pub const BUILTIN_MAZES: &[BuiltinMaze] = &[
    BuiltinMaze {
        name: "umaze",
        text: include_str!("../mazes/umaze.txt"),
        d4rl_goal: Some((3, 1)),
        ogbench_tasks: &[],
        episode_limit: 700,
        origin: "D4RL antmaze-umaze",
    },
    BuiltinMaze {
        name: "medium",
        text: include_str!("../mazes/medium.txt"),
        d4rl_goal: Some((6, 6)),
        ogbench_tasks: &[((1, 1), (6, 6)), ((6, 1), (1, 6)), ((5, 3), (4, 2)), ((6, 5), (6, 1)), ((2, 6), (1, 1))],
        episode_limit: 1000,
        origin: "D4RL antmaze-medium (BIG_MAZE), OGBench antmaze-medium",
    },
    BuiltinMaze {
        name: "large",
        text: include_str!("../mazes/large.txt"),
        d4rl_goal: Some((7, 9)),
        ogbench_tasks: &[((1, 1), (7, 10)), ((5, 4), (7, 1)), ((7, 4), (1, 10)), ((3, 8), (5, 4)), ((1, 1), (5, 4))],
        episode_limit: 1000,
        origin: "D4RL antmaze-large (HARDEST_MAZE), OGBench antmaze-large",
    },
    BuiltinMaze {
        name: "ultra",
        text: include_str!("../mazes/ultra.txt"),
        d4rl_goal: Some((10, 14)),
        ogbench_tasks: &[],
        episode_limit: 2000,
        origin: "TAP's D4RL fork, antmaze-ultra (evaluation map, closed border)",
    },
    BuiltinMaze {
        name: "giant",
        text: include_str!("../mazes/giant.txt"),
        d4rl_goal: None,
        ogbench_tasks: &[
            ((1, 1), (10, 14)),
            ((1, 14), (10, 1)),
            ((8, 14), (1, 1)),
            ((8, 3), (5, 12)),
            ((5, 9), (3, 8)),
        ],
        episode_limit: 3100,
        origin: "OGBench antmaze-giant",
    },
    BuiltinMaze {
        name: "extreme",
        text: include_str!("../mazes/extreme.txt"),
        d4rl_goal: Some((7, 21)),
        ogbench_tasks: &[],
        episode_limit: 4600,
        origin: "qphil's own design (the QPHIL paper's extreme grid is not public)",
    },
];

/// Episode limit for a maze without a published one: 100 env steps per cell of its longest
/// shortest path, at least 700. The reference trot walks
/// about 0.6 m/s at 10 Hz, so a 4 m cell takes about 67 steps; 100 leaves room for corners
/// and action noise. Gives 3100 for giant (31 cells) and 4600 for extreme (46 cells).
pub fn default_episode_limit(longest_path_cells: u32) -> u32 {
    (longest_path_cells * 100).max(700)
}

/// A validated maze grid.
#[derive(Clone, Debug)]
pub struct Maze {
    name: String,
    rows: usize,
    cols: usize,
    walls: Vec<bool>,
    start: Option<Cell>,
    goals: Vec<Cell>,
    /// The benchmark facts, for built-in mazes.
    builtin: Option<&'static BuiltinMaze>,
}

impl Maze {
    /// Parses and validates a maze text; `name` appears in error messages.
    pub fn parse(name: &str, text: &str) -> Result<Maze, MazeError> {
        let name_s = name.to_string();
        // Keep 1-based line numbers; drop leading and trailing blank lines only.
        let lines: Vec<(usize, &str)> = text.lines().enumerate().map(|(k, l)| (k + 1, l.trim_end())).collect();
        let first = lines.iter().position(|(_, l)| !l.is_empty());
        let last = lines.iter().rposition(|(_, l)| !l.is_empty());
        let (first, last) = match (first, last) {
            (Some(f), Some(l)) => (f, l),
            _ => return Err(MazeError::Empty { name: name_s }),
        };
        let rows_text = &lines[first..=last];
        let (first_line, first_row) = rows_text[0];
        let cols = first_row.chars().count();
        let mut walls = Vec::with_capacity(rows_text.len() * cols);
        let mut start: Option<(Cell, usize, usize)> = None;
        let mut goals = Vec::new();
        for (i, &(line, row)) in rows_text.iter().enumerate() {
            let width = row.chars().count();
            if width == 0 {
                return Err(MazeError::BlankRow { name: name_s, line });
            }
            if width != cols {
                return Err(MazeError::Ragged { name: name_s, line, width, expected: cols, first_line });
            }
            for (j, ch) in row.chars().enumerate() {
                let column = j + 1;
                match ch {
                    '#' => walls.push(true),
                    '.' => walls.push(false),
                    'r' => {
                        if let Some((_, other_line, other_column)) = start {
                            return Err(MazeError::MultipleStarts {
                                name: name_s,
                                line: other_line,
                                column: other_column,
                                other_line: line,
                                other_column: column,
                            });
                        }
                        start = Some(((i, j), line, column));
                        walls.push(false);
                    }
                    'g' => {
                        goals.push((i, j));
                        walls.push(false);
                    }
                    _ => return Err(MazeError::UnknownChar { name: name_s, line, column, ch }),
                }
            }
        }
        let rows = rows_text.len();
        if rows < 3 || cols < 3 {
            return Err(MazeError::TooSmall { name: name_s, rows, cols });
        }
        let maze = Maze { name: name_s.clone(), rows, cols, walls, start: start.map(|s| s.0), goals, builtin: None };
        for i in 0..rows {
            for j in 0..cols {
                let border = i == 0 || j == 0 || i == rows - 1 || j == cols - 1;
                if border && !maze.is_wall((i, j)) {
                    return Err(MazeError::OpenBorder { name: name_s, line: rows_text[i].0, column: j + 1 });
                }
            }
        }
        let components = maze.components();
        if components.is_empty() {
            return Err(MazeError::NoFreeCell { name: name_s });
        }
        if components.len() > 1 {
            return Err(MazeError::Disconnected { name: name_s, components });
        }
        Ok(maze)
    }

    /// Reads and validates a maze file.
    pub fn from_file(path: &Path) -> Result<Maze, MazeError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| MazeError::Io { path: path.display().to_string(), message: e.to_string() })?;
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "custom".into());
        Maze::parse(&name, &text)
    }

    /// A built-in maze by name.
    pub fn named(name: &str) -> Option<Maze> {
        builtin_info(name)
            .map(|b| Maze { builtin: Some(b), ..Maze::parse(b.name, b.text).expect("built-in maze is valid") })
    }

    /// The benchmark facts of a built-in maze; `None` for a user's map.
    pub fn builtin(&self) -> Option<&'static BuiltinMaze> {
        self.builtin
    }

    /// Episode limit: the published one for built-ins, [`default_episode_limit`] otherwise.
    pub fn episode_limit(&self) -> u32 {
        match self.builtin {
            Some(b) => b.episode_limit,
            None => default_episode_limit(self.longest_shortest_path().0),
        }
    }

    /// The standard D4RL (start cell, goal cell). Built-ins use the benchmark's goal; a user's
    /// map uses its `r` cell and, of its `g` cells, the one farthest from `r` by BFS.
    pub fn d4rl_cells(&self) -> Result<(Cell, Cell), String> {
        let start = self.start.ok_or_else(|| format!("maze `{}` has no start cell 'r', so no D4RL task", self.name))?;
        if let Some(b) = self.builtin {
            return b.d4rl_goal.map(|g| (start, g)).ok_or_else(|| {
                format!("maze `{}` has no D4RL task ({}); use the OGBench tasks or random pairs", self.name, b.origin)
            });
        }
        let dist = self.distances_from(start);
        self.goals
            .iter()
            .copied()
            .max_by_key(|g| (dist[g.0 * self.cols + g.1], std::cmp::Reverse(*g)))
            .map(|g| (start, g))
            .ok_or_else(|| format!("maze `{}` has no goal cell 'g', so no D4RL task", self.name))
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// The `r` cell, if the map has one.
    pub fn start_cell(&self) -> Option<Cell> {
        self.start
    }
    /// The `g` cells, in reading order.
    pub fn goal_cells(&self) -> &[Cell] {
        &self.goals
    }

    /// True for wall cells and for cells outside the grid.
    pub fn is_wall(&self, (i, j): Cell) -> bool {
        i >= self.rows || j >= self.cols || self.walls[i * self.cols + j]
    }

    pub fn is_free(&self, cell: Cell) -> bool {
        !self.is_wall(cell)
    }

    /// Free cells in row-major order.
    pub fn free_cells(&self) -> Vec<Cell> {
        (0..self.rows).flat_map(|i| (0..self.cols).map(move |j| (i, j))).filter(|&c| self.is_free(c)).collect()
    }

    /// World (x, y) of a cell's centre.
    pub fn cell_center((i, j): Cell) -> [f64; 2] {
        [CELL_SIZE * j as f64 - CELL_SIZE, CELL_SIZE * i as f64 - CELL_SIZE]
    }

    /// The cell containing world position (x, y), or `None` outside the grid.
    pub fn cell_of(&self, [x, y]: [f64; 2]) -> Option<Cell> {
        let i = ((y + 1.5 * CELL_SIZE) / CELL_SIZE).floor();
        let j = ((x + 1.5 * CELL_SIZE) / CELL_SIZE).floor();
        if i < 0.0 || j < 0.0 || i >= self.rows as f64 || j >= self.cols as f64 {
            return None;
        }
        Some((i as usize, j as usize))
    }

    /// The free cell containing world position (x, y), or `None` off the grid or in a wall.
    pub fn free_cell_of(&self, p: [f64; 2]) -> Option<Cell> {
        self.cell_of(p).filter(|&c| self.is_free(c))
    }

    /// Distance from world position `p` to the nearest wall cell's square (negative inside
    /// one). The border is walls, so the grid's cells are all there is to look at.
    pub fn wall_clearance(&self, p: [f64; 2]) -> f64 {
        let h = CELL_SIZE / 2.0;
        let mut best = f64::INFINITY;
        for (i, j) in (0..self.rows).flat_map(|i| (0..self.cols).map(move |j| (i, j))) {
            if !self.is_wall((i, j)) {
                continue;
            }
            let c = Self::cell_center((i, j));
            let dx = (p[0] - c[0]).abs() - h;
            let dy = (p[1] - c[1]).abs() - h;
            let outside = (dx.max(0.0).powi(2) + dy.max(0.0).powi(2)).sqrt();
            let inside = dx.max(dy).min(0.0);
            best = best.min(outside + inside);
        }
        best
    }

    /// World bounds of the whole grid, walls included: ([x_min, y_min], [x_max, y_max]).
    pub fn world_bounds(&self) -> ([f64; 2], [f64; 2]) {
        let h = CELL_SIZE / 2.0;
        let lo = Self::cell_center((0, 0));
        let hi = Self::cell_center((self.rows - 1, self.cols - 1));
        ([lo[0] - h, lo[1] - h], [hi[0] + h, hi[1] + h])
    }

    /// Free 4-neighbours of a cell, in the order +row, -row, +col, -col.
    pub fn neighbours(&self, (i, j): Cell) -> impl Iterator<Item = Cell> + '_ {
        let cand = [(i + 1, j), (i.wrapping_sub(1), j), (i, j + 1), (i, j.wrapping_sub(1))];
        cand.into_iter().filter(move |&c| self.is_free(c))
    }

    /// BFS distance (in cells) from `from` to every cell, row-major; `None` for walls and
    /// unreachable cells.
    pub fn distances_from(&self, from: Cell) -> Vec<Option<u32>> {
        let mut dist = vec![None; self.rows * self.cols];
        if self.is_wall(from) {
            return dist;
        }
        let mut queue = VecDeque::new();
        dist[from.0 * self.cols + from.1] = Some(0);
        queue.push_back(from);
        while let Some(c) = queue.pop_front() {
            let d = dist[c.0 * self.cols + c.1].unwrap();
            for n in self.neighbours(c) {
                let slot = &mut dist[n.0 * self.cols + n.1];
                if slot.is_none() {
                    *slot = Some(d + 1);
                    queue.push_back(n);
                }
            }
        }
        dist
    }

    /// BFS distance in cells between two cells, `None` if either is a wall.
    pub fn distance(&self, a: Cell, b: Cell) -> Option<u32> {
        if self.is_wall(b) {
            return None;
        }
        self.distances_from(a)[b.0 * self.cols + b.1]
    }

    /// The neighbour of `from` on a shortest path to `goal` (ties broken by neighbour order),
    /// or `from` itself when it is the goal. `dist_to_goal` is `distances_from(goal)`.
    pub fn next_cell_toward(&self, from: Cell, dist_to_goal: &[Option<u32>]) -> Option<Cell> {
        let d = dist_to_goal.get(from.0 * self.cols + from.1).copied().flatten()?;
        if d == 0 {
            return Some(from);
        }
        self.neighbours(from).find(|n| dist_to_goal[n.0 * self.cols + n.1] == Some(d - 1))
    }

    /// Vertex cells (OGBench's goal cells for "navigate"): free cells that are not straight
    /// corridor cells, i.e. whose free neighbours are not exactly two opposite ones.
    pub fn vertex_cells(&self) -> Vec<Cell> {
        self.free_cells()
            .into_iter()
            .filter(|&(i, j)| {
                let up = self.is_free((i + 1, j));
                let down = self.is_free((i - 1, j));
                let right = self.is_free((i, j + 1));
                let left = self.is_free((i, j - 1));
                let n = [up, down, right, left].iter().filter(|&&b| b).count();
                !(n == 2 && ((up && down) || (left && right)))
            })
            .collect()
    }

    /// Connected components of free cells (4-connectivity), each in BFS order from its
    /// first cell in reading order.
    pub fn components(&self) -> Vec<Vec<Cell>> {
        let mut label = vec![usize::MAX; self.rows * self.cols];
        let mut comps = Vec::new();
        for start in self.free_cells() {
            if label[start.0 * self.cols + start.1] != usize::MAX {
                continue;
            }
            let k = comps.len();
            let mut comp = vec![start];
            label[start.0 * self.cols + start.1] = k;
            let mut q = 0;
            while q < comp.len() {
                let c = comp[q];
                q += 1;
                for n in self.neighbours(c) {
                    let l = &mut label[n.0 * self.cols + n.1];
                    if *l == usize::MAX {
                        *l = k;
                        comp.push(n);
                    }
                }
            }
            comps.push(comp);
        }
        comps
    }

    /// The longest shortest path between two free cells: (length in cells, from, to).
    pub fn longest_shortest_path(&self) -> (u32, Cell, Cell) {
        let mut best = (0, (0, 0), (0, 0));
        for a in self.free_cells() {
            let d = self.distances_from(a);
            for b in self.free_cells() {
                if let Some(l) = d[b.0 * self.cols + b.1] {
                    if l > best.0 {
                        best = (l, a, b);
                    }
                }
            }
        }
        best
    }

    /// The number of independent cycles of the free-cell graph (edges - cells + 1): 0 for a
    /// tree-shaped maze, where every pair of cells has exactly one route.
    pub fn independent_cycles(&self) -> usize {
        let free = self.free_cells();
        let edges: usize = free.iter().map(|&c| self.neighbours(c).count()).sum::<usize>() / 2;
        edges + 1 - free.len()
    }

    /// The grid back as text, in the parse format.
    pub fn to_text(&self) -> String {
        let mut s = String::with_capacity(self.rows * (self.cols + 1));
        for i in 0..self.rows {
            for j in 0..self.cols {
                let c = (i, j);
                s.push(if self.is_wall(c) {
                    '#'
                } else if self.start == Some(c) {
                    'r'
                } else if self.goals.contains(&c) {
                    'g'
                } else {
                    '.'
                });
            }
            s.push('\n');
        }
        s
    }

    /// The wall cells as disjoint rectangles `(first row, first column, last row, last
    /// column)`, the boxes the physics builds: greedy in row-major order, each rectangle the
    /// longest horizontal run from its first cell, grown down while the rows below repeat it.
    pub fn wall_rects(&self) -> Vec<(usize, usize, usize, usize)> {
        let mut covered = vec![false; self.rows * self.cols];
        let free = |c: &Vec<bool>, i: usize, j: usize| self.is_wall((i, j)) && !c[i * self.cols + j];
        let mut rects = Vec::new();
        for i in 0..self.rows {
            for j in 0..self.cols {
                if !free(&covered, i, j) {
                    continue;
                }
                let mut j1 = j;
                while j1 + 1 < self.cols && free(&covered, i, j1 + 1) {
                    j1 += 1;
                }
                let mut i1 = i;
                while i1 + 1 < self.rows && (j..=j1).all(|jj| free(&covered, i1 + 1, jj)) {
                    i1 += 1;
                }
                for ii in i..=i1 {
                    for jj in j..=j1 {
                        covered[ii * self.cols + jj] = true;
                    }
                }
                rects.push((i, j, i1, j1));
            }
        }
        rects
    }
}

/// The facts of a built-in maze by name.
pub fn builtin_info(name: &str) -> Option<&'static BuiltinMaze> {
    BUILTIN_MAZES.iter().find(|b| b.name == name)
}
