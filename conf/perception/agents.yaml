kind: agents
