"""Dataset tools over the store: statistics (the paper's table), LeRobotDataset v3.0 export."""
