"""The synthetic generator: the Markov chain (chain) and its bank of trajectories (bank), the maps
(maps, and mapfit, their statistics fitted on real maps), the recipe that builds samples
(samples), and the engines that run it over processes or Ray (engines).
"""
