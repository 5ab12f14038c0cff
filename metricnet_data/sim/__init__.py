"""Simulation: cameras, scenes, the ray-casting renderer, navigable grids and synthetic trajectory generation."""
