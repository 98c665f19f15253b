"""Ready-made systems and rewards, importable by users and tests alike."""
