"""The escape policy on the node graph: the session core and the policy_node shell."""
