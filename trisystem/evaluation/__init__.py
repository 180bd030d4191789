"""Evaluation through the running stack (part of the roof: it starts every part and reads the twin's truth, which
no model sees): closed-loop episodes and their tables, and the command groups that report them."""
