"""The simulated forging plant: one producer of the training data and the press for the graph.

Coupled FE mechanics, heat transfer and microstructure of the billet (``process``), the IR
camera, the dataset and VTU writers, the disturbance scenarios and the press node.
"""
