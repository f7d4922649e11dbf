"""Judging grasps in MuJoCo, metrics, dataset generation, export and rendering."""
