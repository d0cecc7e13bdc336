//! COIN's networks (perception modules, adapters, the controller, action heads), the
//! tokenizer, batching, training and in-process evaluation. Not built yet: see issue 3.
