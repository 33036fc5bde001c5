"""SUMO and what drives in it: the engine, the road, controllers, leader profiles, batched runs."""
