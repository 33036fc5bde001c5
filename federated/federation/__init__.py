"""The federation: a vehicle's client, the strategy (FedAvg + reply checks), the builders every runner needs, the runners (in-process, Flower)."""
