//! The pictures of the live episodes: the world from above, and what the agent sees (the
//! legible picture of its observation, as `coin env render` draws it). Each is drawn once per
//! step of its episode, however many clients ask.

use std::collections::BTreeMap;

use coin_env::render::observation_picture;
use coin_env::{ObservationSpace, Observer, Renderer, View};

/// Side of the world's picture, in pixels.
const WORLD_SIZE: usize = 256;

/// Which picture of a live episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Which {
    World,
    Agent,
}

impl std::str::FromStr for Which {
    type Err = String;

    fn from_str(s: &str) -> Result<Which, String> {
        match s {
            "world.png" => Ok(Which::World),
            "agent.png" => Ok(Which::Agent),
            _ => Err(format!("no picture '{s}'; a live episode has world.png and agent.png")),
        }
    }
}

/// A picture and the `(env, step)` it shows.
struct Drawn {
    at: (u32, u32),
    png: Vec<u8>,
}

/// The newest picture of each space's live episode, by what it shows.
pub struct Frames {
    world: Renderer,
    /// The agent's images are at the graph's size.
    observer: Option<(usize, Observer)>,
    cache: BTreeMap<(ObservationSpace, Which), Drawn>,
}

impl Frames {
    pub fn new() -> Frames {
        Frames { world: Renderer::new(WORLD_SIZE).expect("a valid size"), observer: None, cache: BTreeMap::new() }
    }

    /// The PNG of `which` for `space`'s live episode at `(env, step)`, `state` its state then.
    pub fn png(&mut self, space: ObservationSpace, which: Which, at: (u32, u32), state: &coin_env::State, image_size: usize) -> anyhow::Result<Vec<u8>> {
        if let Some(d) = self.cache.get(&(space, which))
            && d.at == at
        {
            return Ok(d.png.clone());
        }
        let png = match which {
            Which::World => self.world.png(View::Top, state),
            Which::Agent => {
                if self.observer.as_ref().is_none_or(|(size, _)| *size != image_size) {
                    self.observer = Some((image_size, Observer::new(image_size).map_err(|e| anyhow::anyhow!("{e}"))?));
                }
                let (_, observer) = self.observer.as_ref().expect("made above");
                observation_picture(&observer.observe(state, space)).png()
            }
        };
        self.cache.insert((space, which), Drawn { at, png: png.clone() });
        Ok(png)
    }
}

impl Default for Frames {
    fn default() -> Frames {
        Frames::new()
    }
}
