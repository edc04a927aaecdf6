"""Tools that make the learned skills inspectable: skill-word statistics, plots and forced-skill rollouts."""
