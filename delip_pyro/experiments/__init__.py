"""The paper's experiment: return and regret vs number of training episodes, per method and variant."""
