"""Reading a set back: inspect and check it (inspection), compare it with real data (compare, c2st),
draw it (drawing), view it in Foxglove (foxglove).
"""
