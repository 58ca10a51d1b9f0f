"""Simulated worlds: arenas, geometric whisker contacts (and MuJoCo whisker physics)."""

from tactile_bb.sim.arena import Arena, arena_from_json, load_arena, paper_arena, pose_grid, random_arena, save_arena
from tactile_bb.sim.contacts import NOISE_PRESETS, Contacts, NoiseModel, Robot, noise_preset, whisker_contacts
