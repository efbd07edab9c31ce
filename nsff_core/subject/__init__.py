"""The moving subject as a layer of its own: drawn from its own frames, opaque, placed where the cameras saw it.

    masks.py      the subjects' masks: the motion masks cleaned (holes filled, specks dropped) and tracked
    placement.py  each subject's depth per frame from the cues there are, each with its spread, combined
    shape.py      the relative depth within a silhouette (a bulge scaled to the subject's size)
    layer.py      baking a run's subject layer beside its sources, and drawing it into any view
"""
