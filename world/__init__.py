"""The synthetic world: roads, traffic, lights, the expert driver, and what a car's
sensors would record of them (five camera views and a LiDAR sweep), with the truth.

Not what runs in the car: the runtime (edge/, runtime/) never imports it. It feeds the
loop through edge.sensors.Frame, as a car's sensors would, and the truth it knows goes
only into losses (training/) and metrics (bench/), never into a model input. No torch.
"""
