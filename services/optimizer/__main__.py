from grasp_stabilizer.services.optimizer.node import main

main()
