"""The scripted operator: a privileged expert per simulator task, playing a person at the rig."""
