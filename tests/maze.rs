//! Maze parsing, validation, geometry and graph queries.

use sim_workers::maze::{default_episode_limit, Maze, MazeError, BUILTIN_MAZES};

fn err(text: &str) -> MazeError {
    Maze::parse("t", text).unwrap_err()
}

#[test]
fn parser_rejects_malformed_maps_naming_line_and_column() {
    assert!(matches!(err("#####\n#..#\n#####\n"), MazeError::Ragged { line: 2, width: 4, expected: 5, .. }));
    let e = err("#####\n#.x.#\n#####\n");
    assert_eq!(e, MazeError::UnknownChar { name: "t".into(), line: 2, column: 3, ch: 'x' });
    assert!(e.to_string().contains("line 2, column 3"), "{e}");
    assert!(matches!(err("#####\n#...#\n##.##\n"), MazeError::OpenBorder { line: 3, column: 3, .. }));
    assert!(matches!(err("#####\n#####\n#####\n"), MazeError::NoFreeCell { .. }));
    assert!(matches!(err("\n \n"), MazeError::Empty { .. }));
    assert!(matches!(
        err("#####\n#r.r#\n#####\n"),
        MazeError::MultipleStarts { line: 2, column: 2, other_column: 4, .. }
    ));
    let e = err("######\n#.#..#\n######\n");
    match &e {
        MazeError::Disconnected { components, .. } => {
            assert_eq!(components.len(), 2);
            assert_eq!(components[0], vec![(1, 1)]);
            assert_eq!(components[1].len(), 2);
        }
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("2 connected components") && e.to_string().contains("line 2, column 4"), "{e}");
    // Trailing spaces, CRLF and blank lines around the grid are fine.
    assert!(Maze::parse("t", "\n#####\r\n#r.g#  \n#####\n\n").is_ok());
}

#[test]
fn cell_position_mapping_round_trips() {
    let maze = Maze::named("large").unwrap();
    assert_eq!(Maze::cell_center((1, 1)), [0.0, 0.0]);
    assert_eq!(Maze::cell_center((7, 9)), [32.0, 24.0]);
    for i in 0..maze.rows() {
        for j in 0..maze.cols() {
            let [x, y] = Maze::cell_center((i, j));
            for (dx, dy) in [(0.0, 0.0), (1.99, -1.99), (-2.0, 1.5)] {
                assert_eq!(maze.cell_of([x + dx, y + dy]), Some((i, j)));
            }
        }
    }
    assert_eq!(maze.cell_of([-6.01, 0.0]), None);
    assert_eq!(maze.cell_of([0.0, 100.0]), None);
}

#[test]
fn bfs_distances_on_a_known_maze() {
    let maze = Maze::named("umaze").unwrap();
    // #####
    // #r..#     (1,1) (1,2) (1,3)
    // ###.#                 (2,3)
    // #g..#     (3,1) (3,2) (3,3)
    let d = maze.distances_from((1, 1));
    let at = |c: (usize, usize)| d[c.0 * maze.cols() + c.1];
    assert_eq!(at((1, 1)), Some(0));
    assert_eq!(at((1, 3)), Some(2));
    assert_eq!(at((2, 3)), Some(3));
    assert_eq!(at((3, 1)), Some(6));
    assert_eq!(at((0, 0)), None);
    assert_eq!(maze.distance((3, 1), (1, 1)), Some(6));
    let to_goal = maze.distances_from((3, 1));
    assert_eq!(maze.next_cell_toward((1, 1), &to_goal), Some((1, 2)));
    assert_eq!(maze.next_cell_toward((2, 3), &to_goal), Some((3, 3)));
    assert_eq!(maze.next_cell_toward((3, 1), &to_goal), Some((3, 1)));
    // Vertex cells: the two dead ends and the four corners; (1,2), (2,3), (3,2) are corridors.
    assert_eq!(maze.vertex_cells(), vec![(1, 1), (1, 3), (3, 1), (3, 3)]);
    assert_eq!(maze.longest_shortest_path(), (6, (1, 1), (3, 1)));
    assert_eq!(maze.independent_cycles(), 0);
}

#[test]
fn builtin_mazes_match_the_reference() {
    let stats: Vec<(&str, usize, u32)> = BUILTIN_MAZES
        .iter()
        .map(|b| {
            let m = Maze::named(b.name).unwrap();
            (b.name, m.free_cells().len(), m.longest_shortest_path().0)
        })
        .collect();
    let ultra = stats.iter().find(|s| s.0 == "ultra").unwrap();
    assert_eq!((ultra.1, ultra.2), (89, 22));
    let medium = Maze::named("medium").unwrap();
    assert_eq!((medium.rows(), medium.cols()), (8, 8));
    assert_eq!(medium.start_cell(), Some((1, 1)));
    assert_eq!(medium.d4rl_cells().unwrap(), ((1, 1), (6, 6)));
    assert_eq!(Maze::named("large").unwrap().d4rl_cells().unwrap().1, (7, 9));
    assert!(Maze::named("giant").unwrap().d4rl_cells().is_err());
    for b in BUILTIN_MAZES {
        let m = Maze::named(b.name).unwrap();
        assert_eq!(m.to_text(), b.text, "{} round-trips through to_text", b.name);
        for &(s, g) in b.ogbench_tasks {
            assert!(m.is_free(s) && m.is_free(g), "{}: OGBench task cells are free", b.name);
        }
        if let Some(g) = b.d4rl_goal {
            assert!(m.is_free(g));
        }
    }
    assert_eq!(Maze::named("umaze").unwrap().episode_limit(), 700);
    assert_eq!(Maze::named("ultra").unwrap().episode_limit(), 2000);
    assert_eq!(Maze::named("giant").unwrap().episode_limit(), default_episode_limit(31));
}

#[test]
fn extreme_is_clearly_harder_than_ultra() {
    let m = Maze::named("extreme").unwrap();
    let free = m.free_cells().len();
    let (longest, a, b) = m.longest_shortest_path();
    assert!(free >= 160, "free cells {free}");
    assert!(longest >= 40, "longest shortest path {longest}");
    // Several routes: many independent cycles, and the two ends of the longest path are
    // joined by two routes that share no cell but the ends (Menger: no single cell separates
    // them).
    assert!(m.independent_cycles() >= 8, "cycles {}", m.independent_cycles());
    let grid: Vec<Vec<char>> = m.to_text().lines().map(|l| l.chars().collect()).collect();
    for c in m.free_cells().into_iter().filter(|&c| c != a && c != b) {
        let mut g = grid.clone();
        g[c.0][c.1] = '#';
        let text: String = g.iter().map(|r| r.iter().collect::<String>() + "\n").collect();
        let joined = match Maze::parse("cut", &text) {
            Ok(cut) => cut.distance(a, b).is_some(),
            Err(MazeError::Disconnected { components, .. }) => {
                components.iter().any(|k| k.contains(&a) && k.contains(&b))
            }
            Err(e) => panic!("{e}"),
        };
        assert!(joined, "removing cell {c:?} separates {a:?} from {b:?}");
    }
    assert_eq!(m.episode_limit(), default_episode_limit(longest));
}

#[test]
fn maze_file_errors_name_the_file() {
    let e = Maze::from_file(std::path::Path::new("/nonexistent/maze.txt")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/maze.txt"), "{e}");
}

#[test]
fn wall_rects_cover_each_wall_cell_exactly_once_in_few_boxes() {
    for b in BUILTIN_MAZES {
        let maze = Maze::named(b.name).unwrap();
        let mut count = vec![0u32; maze.rows() * maze.cols()];
        let rects = maze.wall_rects();
        for &(i0, j0, i1, j1) in &rects {
            assert!(i0 <= i1 && j0 <= j1 && i1 < maze.rows() && j1 < maze.cols(), "{}: {:?}", b.name, (i0, j0, i1, j1));
            for i in i0..=i1 {
                for j in j0..=j1 {
                    count[i * maze.cols() + j] += 1;
                }
            }
        }
        let mut walls = 0;
        for i in 0..maze.rows() {
            for j in 0..maze.cols() {
                let want = u32::from(maze.is_wall((i, j)));
                walls += want;
                assert_eq!(count[i * maze.cols() + j], want, "{}: cell ({i}, {j})", b.name);
            }
        }
        // The outer walls alone are 4 rectangles: the merge must do better than one box per cell.
        assert!(rects.len() * 2 < walls as usize, "{}: {} rectangles for {walls} wall cells", b.name, rects.len());
    }
}
