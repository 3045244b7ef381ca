"""Synthetic drivers: scenarios, driver populations, button labelling, counter-based random words, the batch
simulator (time loop, configuration, execution over devices), dataset generation and the closed-loop drive."""
