"""The moving subject as a layer of its own: drawn from its own frames, opaque, placed where the cameras saw it.

    segment.py    the subject's silhouette in every frame: GrabCut seeded by the studio's box or where the
                  cameras aim, carried along the clip by the flow (prepare runs it)
    masks.py      mask operations the silhouettes are made with (holes filled, components)
    placement.py  each subject's depth per frame from the cues there are, each with its spread, combined
    shape.py      the relative depth within a silhouette (a bulge scaled to the subject's size)
    layer.py      baking a run's subject layer beside its sources, and drawing it into any view
"""
