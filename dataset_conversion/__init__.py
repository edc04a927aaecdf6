"""Converters from LOReL and Meta-World MT10 demos to LeRobotDataset v3."""
