//! Batches: states of any mix of combinations turned into the tensors' buffers. Rows are
//! ordered by observation space so each perception module sees one contiguous group; the
//! prompt of a row is its instruction's tokens then its action space description's.

use std::collections::BTreeMap;

use coin_env::observation::{GRID_LEN, INVENTORY_LEN, INVENTORY_ROWS, LIST_LEN, LIST_ROWS, Observer, symbol, text, write_grid, write_inventory, write_list};
use coin_env::{ActionSpace, ObservationSpace, State};

use crate::controller::Prompts;
use crate::error::{ModelError, Result};
use crate::perception::{InventoryInput, ObsInput};
use crate::state_decoder::{TARGETS, write_target};
use crate::tokenizer::CoinTokenizer;

/// One row to be: a state seen through an observation space, with its prompt.
#[derive(Debug, Clone)]
pub struct Item<'a> {
    pub obs: ObservationSpace,
    pub action: ActionSpace,
    pub state: &'a State,
    /// Instruction tokens (the action description's are added here).
    pub instruction: &'a [u32],
    /// The observation's tokens, if already known (Text and Symbol).
    pub obs_tokens: Option<&'a [u32]>,
    /// The expert's action, for training.
    pub target: u8,
    /// The cell of the expert's next pick, drop or `done`, for the subgoal loss.
    pub subgoal: Option<u8>,
}

/// A batch ready for the model.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Observation groups in row order.
    pub groups: Vec<(ObservationSpace, ObsInput)>,
    pub prompts: Prompts,
    pub action_spaces: Vec<ActionSpace>,
    pub targets: Vec<u32>,
    /// `order[row]` is the index of the row's item in the slice the batch was made from.
    pub order: Vec<usize>,
    /// `[rows, state_decoder::TARGETS]`, when the encoder makes them (for the state loss).
    pub state_targets: Option<Vec<f32>>,
    /// The rows not seen through Grid, and their states as Grid sees them, when the encoder
    /// makes them (for the alignment loss).
    pub grid_anchor: Option<(Vec<usize>, ObsInput)>,
    /// The rows with a subgoal and their cells, when the encoder makes them (for the subgoal
    /// loss).
    pub subgoals: Option<(Vec<usize>, Vec<u32>)>,
    /// For the pointer loss, when the encoder makes them: the rows whose subgoal cell is one of
    /// their perception module's slots, and those slots (see [`BatchEncoder::pointer_slots`]).
    pub pointer_targets: Option<(Vec<usize>, Vec<Vec<u32>>)>,
}

impl Batch {
    pub fn rows(&self) -> usize {
        self.order.len()
    }
}

/// Turns items into batches: holds the tokenizer, the renderer and the tokens of the action
/// space descriptions.
pub struct BatchEncoder {
    pub tokenizer: CoinTokenizer,
    observer: Observer,
    descriptions: BTreeMap<ActionSpace, Vec<u32>>,
    pad: u32,
    /// Whether batches carry the state decoder's targets.
    pub state_targets: bool,
    /// Whether batches carry every other row's state as Grid sees it.
    pub grid_anchor: bool,
    /// Whether samples and batches carry the expert's subgoal.
    pub subgoal_targets: bool,
    /// Whether batches carry the pointer's target slots (with a pointer).
    pub pointer_targets: Option<PointerLayout>,
    /// The token that ends a sentence, which splits Text and Symbol into objects.
    period: Option<u32>,
}

/// What mapping a cell to its slots needs to know of the model: whether TopView's and
/// SideView's slots are cells (the `cells` encoder) or not (the CNN, ResNet-18).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PointerLayout {
    pub image_cells: bool,
}

impl BatchEncoder {
    pub fn new(tokenizer: CoinTokenizer, image_size: usize) -> Result<BatchEncoder> {
        let observer = Observer::new(image_size).map_err(|e| ModelError::Invalid(e.to_string()))?;
        let mut descriptions = BTreeMap::new();
        for &a in ActionSpace::ALL {
            descriptions.insert(a, tokenizer.encode(&a.description())?);
        }
        let pad = tokenizer.pad_id();
        let period = tokenizer.period_id();
        Ok(BatchEncoder {
            tokenizer,
            observer,
            descriptions,
            pad,
            state_targets: false,
            grid_anchor: false,
            subgoal_targets: false,
            pointer_targets: None,
            period,
        })
    }

    /// Batches that carry what the model's auxiliary losses need (state targets, Grid anchors,
    /// subgoals, the pointer's targets).
    pub fn for_losses_of(mut self, m: &crate::config::ModelConfig) -> BatchEncoder {
        // With a pointer the targets come along even unweighed: the learning benchmark reports
        // where it points.
        (self.state_targets, self.grid_anchor, self.subgoal_targets) = (m.state_loss > 0.0, m.align_loss > 0.0, m.subgoal_loss > 0.0);
        self.for_pointer_of(m)
    }

    /// Batches that carry the pointer's targets, for a model with a pointer (a module trained
    /// against a frozen one learns from them too).
    pub fn for_pointer_of(mut self, m: &crate::config::ModelConfig) -> BatchEncoder {
        self.subgoal_targets |= m.pointer;
        self.pointer_targets =
            m.pointer.then_some(PointerLayout { image_cells: m.image_encoder == crate::perception::image::ImageBackbone::Cells && !m.resnet18() });
        self
    }

    /// The slots of `item`'s perception module that show its subgoal cell: the cell for Grid
    /// and the cell-wise images (49 cells row-major, then the inventory); for List the row of
    /// the object there (row 0 is the agent, then the floor objects row-major); for Text and
    /// Symbol that object's sentence (the agent's sentence first, then one per floor object,
    /// row-major). Empty where no slot shows it: an empty cell in List, Text or Symbol, any
    /// cell of the CNN's images.
    pub fn pointer_slots(&self, item: &Item, layout: PointerLayout) -> Vec<u32> {
        let Some(cell) = item.subgoal else { return Vec::new() };
        let object_rank = || item.state.floor_objects_row_major().into_iter().position(|(_, p)| p.cell() == cell as usize);
        match item.obs {
            ObservationSpace::Grid => vec![cell as u32],
            ObservationSpace::TopView | ObservationSpace::SideView if layout.image_cells => vec![cell as u32],
            ObservationSpace::TopView | ObservationSpace::SideView => Vec::new(),
            ObservationSpace::List | ObservationSpace::Text | ObservationSpace::Symbol => object_rank().map(|k| vec![1 + k as u32]).unwrap_or_default(),
        }
    }

    /// The tokens of a Text or Symbol observation.
    pub fn observation_tokens(&self, obs: ObservationSpace, s: &State) -> Result<Vec<u32>> {
        match obs {
            ObservationSpace::Text => self.tokenizer.encode(&text(s)),
            ObservationSpace::Symbol => self.tokenizer.encode(&symbol(s)),
            _ => Ok(Vec::new()),
        }
    }

    /// Text or Symbol observations' tokens as a perception module's input, padded and split
    /// into sentences by this encoder's tokenizer.
    pub fn tokens_input(&self, rows: &[Vec<u32>]) -> ObsInput {
        ObsInput::tokens(rows, self.pad, self.period)
    }

    pub fn encode(&self, items: &[Item]) -> Result<Batch> {
        let mut order: Vec<usize> = (0..items.len()).collect();
        order.sort_by_key(|&i| items[i].obs);
        let mut groups = Vec::new();
        let mut start = 0;
        while start < order.len() {
            let space = items[order[start]].obs;
            let end = start + order[start..].iter().take_while(|&&i| items[i].obs == space).count();
            let members: Vec<&Item> = order[start..end].iter().map(|&i| &items[i]).collect();
            groups.push((space, self.group(space, &members)?));
            start = end;
        }
        let prompts: Vec<Vec<u32>> = order.iter().map(|&i| [items[i].instruction, &self.descriptions[&items[i].action]].concat()).collect();
        Ok(Batch {
            groups,
            prompts: Prompts::new(&prompts),
            action_spaces: order.iter().map(|&i| items[i].action).collect(),
            targets: order.iter().map(|&i| items[i].target as u32).collect(),
            state_targets: self.state_targets.then(|| {
                let mut t = vec![0f32; order.len() * TARGETS];
                for (row, &i) in order.iter().enumerate() {
                    write_target(items[i].state, &mut t[row * TARGETS..(row + 1) * TARGETS]);
                }
                t
            }),
            grid_anchor: match self.grid_anchor {
                true => {
                    let rows: Vec<usize> = (0..order.len()).filter(|&r| items[order[r]].obs != ObservationSpace::Grid).collect();
                    let members: Vec<&Item> = rows.iter().map(|&r| &items[order[r]]).collect();
                    Some((rows, self.group(ObservationSpace::Grid, &members)?))
                }
                false => None,
            },
            subgoals: self.subgoal_targets.then(|| {
                let rows: Vec<usize> = (0..order.len()).filter(|&r| items[order[r]].subgoal.is_some()).collect();
                let cells = rows.iter().map(|&r| items[order[r]].subgoal.expect("filtered") as u32).collect();
                (rows, cells)
            }),
            pointer_targets: match self.pointer_targets {
                Some(layout) => {
                    let (mut rows, mut slots) = (Vec::new(), Vec::new());
                    for (r, &i) in order.iter().enumerate() {
                        let s = self.pointer_slots(&items[i], layout);
                        if !s.is_empty() {
                            rows.push(r);
                            slots.push(s);
                        }
                    }
                    Some((rows, slots))
                }
                None => None,
            },
            order,
        })
    }

    /// A batch of observations as the world gives them, not of states: one observation space,
    /// one action space, each row's instruction tokens. For a caller that holds observations
    /// and no states (Python's `coin_gym.Agent`); rows stay in their order.
    pub fn encode_observed(&self, obs: ObservationSpace, action: ActionSpace, input: ObsInput, instructions: &[Vec<u32>]) -> Batch {
        let n = instructions.len();
        let prompts: Vec<Vec<u32>> = instructions.iter().map(|i| [&i[..], &self.descriptions[&action]].concat()).collect();
        Batch {
            groups: vec![(obs, input)],
            prompts: Prompts::new(&prompts),
            action_spaces: vec![action; n],
            targets: vec![0; n],
            order: (0..n).collect(),
            state_targets: None,
            grid_anchor: None,
            subgoals: None,
            pointer_targets: None,
        }
    }

    fn inventory(members: &[&Item]) -> InventoryInput {
        let n = members.len();
        let mut inv = InventoryInput { rows: vec![0.0; n * INVENTORY_LEN], mask: vec![0.0; n * INVENTORY_ROWS] };
        for (k, it) in members.iter().enumerate() {
            write_inventory(it.state, &mut inv.rows[k * INVENTORY_LEN..(k + 1) * INVENTORY_LEN], &mut inv.mask[k * INVENTORY_ROWS..(k + 1) * INVENTORY_ROWS]);
        }
        inv
    }

    fn group(&self, space: ObservationSpace, members: &[&Item]) -> Result<ObsInput> {
        let n = members.len();
        Ok(match space {
            ObservationSpace::Text | ObservationSpace::Symbol => {
                let tokens: Vec<Vec<u32>> = members
                    .iter()
                    .map(|it| match it.obs_tokens {
                        Some(t) => Ok(t.to_vec()),
                        None => self.observation_tokens(space, it.state),
                    })
                    .collect::<Result<_>>()?;
                self.tokens_input(&tokens)
            }
            ObservationSpace::Grid => {
                let mut cells = vec![0.0; n * GRID_LEN];
                for (k, it) in members.iter().enumerate() {
                    write_grid(it.state, &mut cells[k * GRID_LEN..(k + 1) * GRID_LEN]);
                }
                ObsInput::Grid { cells, inventory: Self::inventory(members) }
            }
            ObservationSpace::List => {
                let mut rows = vec![0.0; n * LIST_LEN];
                let mut mask = vec![0.0; n * LIST_ROWS];
                for (k, it) in members.iter().enumerate() {
                    write_list(it.state, &mut rows[k * LIST_LEN..(k + 1) * LIST_LEN], &mut mask[k * LIST_ROWS..(k + 1) * LIST_ROWS]);
                }
                ObsInput::List { rows, mask, inventory: Self::inventory(members) }
            }
            ObservationSpace::TopView | ObservationSpace::SideView => {
                let view = space.view().expect("an image space");
                let size = self.observer.renderer().size();
                let frame = 3 * size * size;
                let mut pixels = vec![0u8; n * frame];
                for (k, it) in members.iter().enumerate() {
                    self.observer.renderer().render(view, it.state, &mut pixels[k * frame..(k + 1) * frame]);
                }
                ObsInput::Image { pixels, size, inventory: Self::inventory(members) }
            }
        })
    }
}
