# One shard of a skyfix plan per pod: completion index K builds shard K into
# /data/shards/K.sqlite on a shared volume.
#
#   skyfix plan ... -o plan.json           # prints the number of shards, N
#   kubectl create configmap skyfix-plan --from-file=plan.json
#   # set completions (and parallelism) below to N, the image to yours, then:
#   kubectl apply -f deploy/k8s/build-job.yaml
#   kubectl wait --for=condition=complete job/skyfix-build --timeout=24h
#   skyfix catalog -o region.catalog /data/shards/*.sqlite   # on a pod or host with /data
#
# The plan's mosaic paths must resolve inside the pod: under /data (the volume below) or
# GDAL virtual file system paths (/vsis3/..., /vsicurl/...; give the credentials GDAL
# reads, e.g. AWS_ACCESS_KEY_ID, through a Secret). A pod that dies is retried (up to
# backoffLimitPerIndex) and resumes its shard where it stopped; other indexes go on.
apiVersion: batch/v1
kind: Job
metadata:
  name: skyfix-build
spec:
  completionMode: Indexed
  completions: 4          # the plan's number of shards
  parallelism: 4          # pods at a time
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: build
          image: skyfix:latest   # an image with the skyfix binary, GDAL and the model
          command: ["/bin/sh", "-c"]
          args:
            - >-
              mkdir -p /data/shards &&
              exec skyfix build --plan /plan/plan.json
              --shard "$JOB_COMPLETION_INDEX"
              --db "/data/shards/$JOB_COMPLETION_INDEX.sqlite" --quiet
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: plan, mountPath: /plan, readOnly: true}
            - {name: data, mountPath: /data}
      volumes:
        - name: plan
          configMap: {name: skyfix-plan}
        - name: data
          persistentVolumeClaim: {claimName: skyfix-data}   # ReadWriteMany: every pod writes its shard
