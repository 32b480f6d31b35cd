"""Floor 2: the work. Each stage has typed inputs and outputs and knows nothing of argv or terminals."""
