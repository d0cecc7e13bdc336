//! The List and Grid observations and the inventory tensor, as flat f32 buffers in row-major
//! order of the shapes below.

use crate::state::{GRID_SIZE, MAX_OBJECTS, State};

/// List: `[5, 28]`, row 0 the agent, then floor objects in row-major order, then zero rows.
pub const LIST_ROWS: usize = 1 + MAX_OBJECTS;
/// `[is_agent, is_object, x one-hot 7, y one-hot 7, direction one-hot 4, shape one-hot 4, color one-hot 4]`.
pub const LIST_WIDTH: usize = 2 + 7 + 7 + 4 + 4 + 4;
pub const LIST_LEN: usize = LIST_ROWS * LIST_WIDTH;

/// Grid: `[13, 7, 7]`: channel 0 the agent, 1..=4 shape, 5..=8 color, 9..=12 the agent's facing.
pub const GRID_CHANNELS: usize = 13;
const CELLS: usize = GRID_SIZE as usize * GRID_SIZE as usize;
pub const GRID_LEN: usize = GRID_CHANNELS * CELLS;

/// Inventory: `[4, 8]`, bottom to top: shape one-hot 4, color one-hot 4.
pub const INVENTORY_ROWS: usize = MAX_OBJECTS;
pub const INVENTORY_WIDTH: usize = 8;
pub const INVENTORY_LEN: usize = INVENTORY_ROWS * INVENTORY_WIDTH;

const X: usize = 2;
const Y: usize = X + 7;
const DIR: usize = Y + 7;
const SHAPE: usize = DIR + 4;
const COLOR: usize = SHAPE + 4;

/// Writes the List observation: `rows` is `[5, 28]`, `mask` is `[5]` (1 for a used row).
pub fn write_list(s: &State, rows: &mut [f32], mask: &mut [f32]) {
    assert_eq!(rows.len(), LIST_LEN, "list rows buffer");
    assert_eq!(mask.len(), LIST_ROWS, "list mask buffer");
    rows.fill(0.0);
    mask.fill(0.0);
    let agent = &mut rows[..LIST_WIDTH];
    agent[0] = 1.0;
    agent[X + s.agent.x as usize] = 1.0;
    agent[Y + s.agent.y as usize] = 1.0;
    agent[DIR + s.dir.index()] = 1.0;
    mask[0] = 1.0;
    for (k, (o, p)) in s.floor_objects_row_major().into_iter().enumerate() {
        let row = &mut rows[(k + 1) * LIST_WIDTH..(k + 2) * LIST_WIDTH];
        row[1] = 1.0;
        row[X + p.x as usize] = 1.0;
        row[Y + p.y as usize] = 1.0;
        row[SHAPE + o.shape.index()] = 1.0;
        row[COLOR + o.color.index()] = 1.0;
        mask[k + 1] = 1.0;
    }
}

/// Writes the Grid observation, `[13, 7, 7]` (channels, y, x).
pub fn write_grid(s: &State, out: &mut [f32]) {
    assert_eq!(out.len(), GRID_LEN, "grid buffer");
    out.fill(0.0);
    let at = |channel: usize, cell: usize| channel * CELLS + cell;
    let a = s.agent.cell();
    out[at(0, a)] = 1.0;
    out[at(9 + s.dir.index(), a)] = 1.0;
    for (o, p) in s.floor_objects() {
        out[at(1 + o.shape.index(), p.cell())] = 1.0;
        out[at(5 + o.color.index(), p.cell())] = 1.0;
    }
}

/// Writes the inventory tensor: `rows` is `[4, 8]`, `mask` is `[4]`, bottom to top.
pub fn write_inventory(s: &State, rows: &mut [f32], mask: &mut [f32]) {
    assert_eq!(rows.len(), INVENTORY_LEN, "inventory rows buffer");
    assert_eq!(mask.len(), INVENTORY_ROWS, "inventory mask buffer");
    rows.fill(0.0);
    mask.fill(0.0);
    for (k, o) in s.inventory().into_iter().enumerate() {
        rows[k * INVENTORY_WIDTH + o.shape.index()] = 1.0;
        rows[k * INVENTORY_WIDTH + 4 + o.color.index()] = 1.0;
        mask[k] = 1.0;
    }
}
