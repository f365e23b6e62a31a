"""Envs, scripted experts, demonstration collection and evaluation rollouts."""
