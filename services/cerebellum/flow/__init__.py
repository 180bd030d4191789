"""The learned Cerebellum: a flow-matching action-chunk policy trained from scratch on the twin's demonstrations
(``config`` / ``model`` / ``processor``, its data, training and evaluation, and the ``flow`` backend)."""
