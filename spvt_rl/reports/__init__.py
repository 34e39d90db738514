"""What the commands write for people: tables (CSV, markdown), JSON summaries and PNG figures.

One module per subject (a stage's artifact, an evaluation, the pipeline's report). The modules
only format numbers the other layers computed; none trains, rolls out or verifies.
"""
