"""The sim_hand service."""
