"""The robot agent: a robot (the MuJoCo twin or hardware) behind a small interface, streaming to the orchestrator."""
